"""ssl-pose: DAU-Net and semi-supervised 2D pose estimation of surgical instruments.

A TensorFlow 2 reproduction of Kayhan et al., "Deep Attention Based Semi-Supervised 2D-Pose
Estimation for Surgical Instruments" (arXiv:1912.04618).
"""

__version__ = "0.2.0"
