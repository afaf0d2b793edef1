"""Deprecated path, kept until the import rewrite: use acquisition.scan.projector_response."""

# ruff: noqa: F401
from .scan.projector_response import (MIN_RAMP_LEVELS, ProjectorResponse, RESPONSE_KINDS,
                                      fit_projector_response, ramp_levels, _finite, _num)

__all__ = [
    "RESPONSE_KINDS", "MIN_RAMP_LEVELS", "ProjectorResponse", "fit_projector_response",
    "ramp_levels",
]
