"""Deprecated path, kept until the import rewrite: use tests.emulators (test tools)."""

# ruff: noqa: F401
from tests.emulators import (FakeGigECamera, GrblEmulator, PtyEmulator, ZaberEmulator,
                             gvcp_read_register)
