"""absl-flag entry points, one per job: ``python -m experiments.<job> --help``."""
import ssl_pose  # noqa: F401  (before any entry point imports TensorFlow: its CPU kernels)
