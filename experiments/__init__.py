"""absl-flag entry points, one per job: ``python -m experiments.<job> --help``."""
