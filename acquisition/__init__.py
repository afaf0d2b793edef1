"""Acquisition and data: the scanner and everything after it, by role.

* ``scan/``, ``capture/``, ``devices/``, ``simulator/``: the scan format, acquiring a scan with
  a rig (real or simulated) and the devices it drives;
* ``reconstruction/``: one module per stage (corrections, calibration, structured light,
  photometric stereo, fusion, colour) and ``pipeline``, which only chains them;
* ``evaluation/`` (accuracy, the paper's table), ``export/`` (maps, meshes, renders, viewer),
  ``batch/`` (collections of scans), ``merge/`` (several views into one closed surface).

Public API (imported lazily so that ``import acquisition`` stays cheap)::

    from acquisition import load_scan, simulate, reconstruct, SimulationConfig, ReconstructConfig
"""


def _version() -> str:
    """The installed distribution's version: pyproject.toml is its one source.  A checkout
    run without installing it (no metadata) reports ``0+unknown``."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("reliefscan")
    except PackageNotFoundError:
        return "0+unknown"


__version__ = _version()

_EXPORTS = {
    "load_scan": ("scan", "load_scan"),
    "Scan": ("scan", "Scan"),
    "ScanWriter": ("scan", "ScanWriter"),
    "ReliefscanError": ("errors", "ReliefscanError"),
    "ScanFormatError": ("errors", "ScanFormatError"),
    "simulate": ("simulator", "simulate"),
    "SimulationConfig": ("simulator", "SimulationConfig"),
    "Optics": ("simulator", "Optics"),
    "reconstruct": ("reconstruction.pipeline", "reconstruct"),
    "ReconstructConfig": ("reconstruction.pipeline", "ReconstructConfig"),
    "evaluate": ("evaluation.metrics", "evaluate"),
    "read_maps": ("export.outputs", "read_maps"),
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name):
    if name in _EXPORTS:
        import importlib

        mod, attr = _EXPORTS[name]
        return getattr(importlib.import_module(f"{__name__}.{mod}"), attr)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
