"""Deprecated path, kept until the import rewrite: use acquisition.scan."""

# ruff: noqa: F401,F403
from .scan.validation import *
from .scan.validation import __all__, AZIMUTH_TOL_DEG, FRAMES_DIR, PERIOD_TOL_MM
