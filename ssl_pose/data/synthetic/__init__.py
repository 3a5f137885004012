"""Synthetic stand-in for EndoVis'15 and RMIT, written in the real datasets' layouts.

The real frames cannot be downloaded here, so the project trains and evaluates on procedural
scenes by default: laparoscopic tissue with articulated instruments (EndoVis-like, test
sequences 5-6 with an instrument geometry never seen in training) and retinal fundus views
with a forceps (RMIT-like). Everything is deterministic in the seed; sizes come from one
table per dataset (``profiles``).

    root = ensure_synthetic("endovis", profile="quick")   # generated once, then reused
"""
from ssl_pose.data.synthetic.ensure import (
    check_replaceable, ensure_synthetic, generate_atomically, is_synthetic_output)
from ssl_pose.data.synthetic.profiles import ENDOVIS_SIZES, PROFILES, RMIT_SIZES
from ssl_pose.data.synthetic.writer import (
    GENERATOR_VERSION, MARKER_FILE, generate_endovis, generate_rmit, read_marker, rmit_frame_name)

__all__ = [
    "ENDOVIS_SIZES", "GENERATOR_VERSION", "MARKER_FILE", "PROFILES", "RMIT_SIZES",
    "check_replaceable", "ensure_synthetic", "generate_atomically", "generate_endovis",
    "generate_rmit", "is_synthetic_output", "read_marker", "rmit_frame_name",
]
