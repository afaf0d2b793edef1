"""Old name of :mod:`kernels.shadows` (cast shadows), kept so that existing imports work.

Import from :mod:`kernels.shadows`; this shim goes once nothing imports it.
"""

from kernels.shadows import cast_shadows, cast_shadows_reference

__all__ = ["cast_shadows", "cast_shadows_reference"]
