"""The scan format v1 (being split into model, validation, reader and writer)."""

from .validation import *  # noqa: F401,F403
from .validation import __all__  # noqa: F401
