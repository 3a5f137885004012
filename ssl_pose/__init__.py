"""ssl-pose: DAU-Net and semi-supervised 2D pose estimation of surgical instruments.

A TensorFlow 2 reproduction of Kayhan et al., "Deep Attention Based Semi-Supervised 2D-Pose
Estimation for Surgical Instruments" (arXiv:1912.04618).

Importing the package asks TensorFlow for its oneDNN CPU kernels before TensorFlow loads
(``ssl_pose.hardware.use_onednn_kernels``).
"""

from ssl_pose import hardware as _hardware

_hardware.use_onednn_kernels()

__version__ = "0.2.0"
