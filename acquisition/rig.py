"""Deprecated path, kept until the import rewrite: use acquisition.capture.rig."""

# ruff: noqa: F401
from .capture.rig import (Rig, load_rig_file, open_rig, parse_sim_spec, _CAMERA_KEYS,
                          _GENICAM_KEYS, _GRBL_KEYS, _PROJECTOR_KEYS, _SIM_ALIASES, _SIM_FLAGS,
                          _SIM_PROJECTOR_KEYS, _SIM_STAGE_KEYS, _TOP_KEYS, _ZABER_KEYS,
                          _check_keys, _fail, _get, _make_axis, _make_camera, _make_genicam,
                          _make_projector, _pair, _parse_value, _response, _rig_from_table,
                          _sim_config, _simulated_rig)

__all__ = [
    "Rig", "open_rig", "load_rig_file", "parse_sim_spec",
]
