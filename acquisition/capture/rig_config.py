"""Rig tables to devices: the key and type checks of a rig file, each driver's table made into
its device, and the simulated rig's settings (``sim:TARGET,...`` or ``[simulator]``).

Used by :mod:`.rig` (``open_rig``); every error is a
:class:`~acquisition.devices.errors.RigConfigError` naming the table and key.
"""

from __future__ import annotations

import dataclasses
import difflib
from typing import Any, Mapping

from ..devices.base import Camera, Projector
from ..devices.errors import RigConfigError
from ..scan import Response

__all__ = ["parse_sim_spec", "sim_config"]

_SIM_ALIASES = {
    "pitch": "pixel_pitch_mm",
    "azimuths": "n_azimuths",
    "periods": "n_periods",
    "finest": "finest_period_mm",
    "noise": "noise_sigma",
    "dark": "n_dark",
    "step": "true_step_deg",
    "delay": "delay_s",
    "averaging": "exposures_averaged",
    "shape": "image_shape",
    "tablet_size": "tablet_size_mm",
    "profile": "rig_profile",
}
_SIM_FLAGS = {
    "no_color": ("color", False),
    "no_fringes": ("fringes", False),
    "no_shadows": ("shadows", False),
}


# ----------------------------------------------------------------------------- parsing helpers


def _fail(where: str, message: str):
    raise RigConfigError(f"{where}: {message}")


def _check_keys(table: Mapping, allowed, where: str) -> None:
    if not isinstance(table, Mapping):
        _fail(where, f"expected a table, found {table!r}")
    for k in table:
        if k not in allowed:
            near = difflib.get_close_matches(str(k), list(allowed), n=1)
            _fail(
                where,
                f"unknown key {k!r}"
                + (f" (did you mean {near[0]!r}?)" if near else "")
                + f"; allowed: {', '.join(allowed)}",
            )


def _get(table: Mapping, key: str, where: str, kind, default=None, required=False):
    if key not in table:
        if required:
            _fail(where, f"missing {key!r}")
        return default
    v = table[key]
    ok = {
        float: lambda x: isinstance(x, (int, float)) and not isinstance(x, bool),
        int: lambda x: isinstance(x, int) and not isinstance(x, bool),
        bool: lambda x: isinstance(x, bool),
        str: lambda x: isinstance(x, str),
        "port": lambda x: isinstance(x, (str, int)) and not isinstance(x, bool),
    }[kind](v)
    if not ok:
        name = kind if isinstance(kind, str) else kind.__name__
        _fail(where, f"{key} = {v!r}: expected {'a' if name != 'int' else 'an'} {name}")
    return float(v) if kind is float else v


def _response(table, where: str) -> Response:
    if table is None:
        return Response()
    if not isinstance(table, Mapping):
        _fail(where, 'response: expected a table like {type = "gamma", gamma = 2.2}')
    try:
        return Response(
            table.get("type", "linear"),
            table.get("gamma"),
            tuple(table["table"]) if "table" in table else None,
        )
    except (ValueError, TypeError) as exc:
        _fail(where, f"response: {exc}")


def _passed_on(table: Mapping, keys, read_here) -> dict:
    """The entries of ``table`` under ``keys`` (a driver's allowed keys) but not ``read_here``
    (those the factory reads itself): the driver's keyword arguments, as they are."""
    return {k: table[k] for k in keys if k in table and k not in read_here}


# ----------------------------------------------------------------------------- drivers

_CAMERA_KEYS = (
    "driver",
    "device",
    "width",
    "height",
    "bit_depth",
    "response",
    "exposure_ms",
    "gain",
    "exposure_units",
    "flush_frames",
    "timeout_s",
    "backend",
    "convert_rgb",
)
_GENICAM_KEYS = (
    "driver",
    "device",
    "pixel_format",
    "bit_depth",
    "response",
    "exposure_ms",
    "gain",
    "black_level",
    "trigger",
    "flush_frames",
    "buffers",
    "timeout_s",
    "retries",
    "width",
    "height",
    "offset_x",
    "offset_y",
    "binning",
    "packet_size",
    "features",
)
_PROJECTOR_KEYS = (
    "driver",
    "display",
    "width",
    "height",
    "mm_per_pixel",
    "fringe_axis",
    "fringe_sign",
    "gamma",
    "phase_increases",
    "settle_s",
    "windowed",
    "verify",
)
# stand-ins for a dry run with a real camera (or a test against an emulated one): they show
# and move nothing, and record what they were asked
_SIM_PROJECTOR_KEYS = ("driver", "phase_increases")
_SIM_STAGE_KEYS = ("driver",)


def _serial_stage_keys(scale: tuple, options: tuple) -> tuple:
    """The keys of a serial stage's table (Zaber, GRBL): the port and the timing options every
    serial stage takes, with the driver's addressing and scale keys (``scale``) and its own
    options (``options``) in their places."""
    return (
        "driver",
        "port",
        "baudrate",
        *scale,
        "zero_offset_deg",
        "zero_offset_mm",
        "timeout_s",
        "move_timeout_s",
        "poll_s",
        "settle_s",
        "retries",
        *options,
        "home_on_open",
        "tolerance_deg",
        "tolerance_mm",
    )


_ZABER_KEYS = _serial_stage_keys(
    ("device", "axis", "steps_per_degree", "steps_per_mm"), ("message_ids", "checksum")
)
_GRBL_KEYS = _serial_stage_keys(
    ("axis", "units_per_degree", "units_per_mm"), ("home_command", "startup_s", "unlock_on_open")
)


def _make_genicam(t: Mapping, where: str) -> Camera:
    _check_keys(t, _GENICAM_KEYS, where)
    from ..devices.genicam import GenICamCamera

    kw: dict[str, Any] = {}
    for k, kind in (
        ("pixel_format", str),
        ("bit_depth", int),
        ("exposure_ms", float),
        ("gain", float),
        ("black_level", float),
        ("trigger", str),
        ("flush_frames", int),
        ("buffers", int),
        ("timeout_s", float),
        ("retries", int),
        ("width", int),
        ("height", int),
        ("offset_x", int),
        ("offset_y", int),
        ("binning", int),
    ):
        if k in t:
            kw[k] = _get(t, k, where, kind)
    if "packet_size" in t:
        v = t["packet_size"]
        if not (v == "auto" or (isinstance(v, int) and not isinstance(v, bool))):
            _fail(where, f"packet_size = {v!r}: expected bytes (an integer) or 'auto'")
        kw["packet_size"] = v
    if "features" in t:
        f = t["features"]
        if not isinstance(f, Mapping) or not all(
            isinstance(v, (bool, int, float, str)) for v in f.values()
        ):
            _fail(
                where,
                "features: expected a table of GenICam feature = value (boolean, "
                "number or string), e.g. {ReverseX = false, LUTEnable = false}",
            )
        kw["features"] = dict(f)
    device = _get(t, "device", where, "port", None)
    try:
        return GenICamCamera(
            None if device is None else str(device),
            response=_response(t.get("response"), where),
            **kw,
        )
    except (TypeError, ValueError) as exc:
        _fail(where, str(exc).replace("genicam camera: ", ""))


def _make_camera(t: Mapping, where: str) -> Camera:
    driver = _get(t, "driver", where, str, required=True)
    if driver == "genicam":
        return _make_genicam(t, where)
    if driver != "opencv":
        _fail(
            where,
            f"driver {driver!r}: expected 'genicam' (GigE Vision / USB3 Vision "
            "through Aravis) or 'opencv' (or a [simulator] rig)",
        )
    _check_keys(t, _CAMERA_KEYS, where)
    from ..devices.opencv_camera import OpenCVCamera

    kw = _passed_on(t, _CAMERA_KEYS, ("driver", "device", "response"))
    try:
        return OpenCVCamera(
            _get(t, "device", where, "port", 0), response=_response(t.get("response"), where), **kw
        )
    except (TypeError, ValueError) as exc:
        _fail(where, str(exc))


def _make_projector(t: Mapping, where: str) -> Projector:
    driver = _get(t, "driver", where, str, required=True)
    if driver == "simulated":
        _check_keys(t, _SIM_PROJECTOR_KEYS, where)
        from ..devices.simulated import SimulatedProjector

        pi = _get(t, "phase_increases", where, str, "toward_light")
        if pi not in ("toward_light", "away_from_light"):
            _fail(where, f"phase_increases {pi!r}: expected 'toward_light' or 'away_from_light'")
        return SimulatedProjector(pi)
    if driver not in ("window", "pygame"):
        _fail(
            where,
            f"driver {driver!r}: expected 'window' (a full-screen pygame window) or "
            "'simulated' (shows nothing: a dry run)",
        )
    _check_keys(t, _PROJECTOR_KEYS, where)
    from ..devices.projector_window import WindowProjector

    size = (int(t["width"]), int(t["height"])) if "width" in t and "height" in t else None
    kw = _passed_on(t, _PROJECTOR_KEYS, ("driver", "width", "height"))
    if kw.get("phase_increases", "toward_light") not in ("toward_light", "away_from_light"):
        _fail(
            where,
            f"phase_increases {kw['phase_increases']!r}: expected 'toward_light' or "
            "'away_from_light'",
        )
    try:
        return WindowProjector(size=size, **kw)
    except (TypeError, ValueError) as exc:
        _fail(where, str(exc))


def _make_axis(t: Mapping, where: str, rotary: bool, links: dict):
    from ..devices.serial_link import SerialLink

    driver = _get(t, "driver", where, str, required=True)
    unit = "degree" if rotary else "mm"
    suffix = "deg" if rotary else "mm"
    if driver == "simulated":
        if not rotary:
            _fail(
                where,
                "driver 'simulated': only the rotation stage has a simulated stand-in; "
                "leave [elevation] out",
            )
        _check_keys(t, _SIM_STAGE_KEYS, where)
        from ..devices.simulated import SimulatedStage

        return SimulatedStage()
    if driver == "zaber":
        _check_keys(t, _ZABER_KEYS, where)
    elif driver == "grbl":
        _check_keys(t, _GRBL_KEYS, where)
    else:
        _fail(
            where,
            f"driver {driver!r}: expected 'zaber' or 'grbl' (or 'simulated', which "
            "moves nothing: a dry run)",
        )
    port = str(_get(t, "port", where, "port", required=True))
    baud = _get(t, "baudrate", where, int, 115200)
    timeout = _get(t, "timeout_s", where, float, 1.0)
    key = (driver, port)
    if key not in links:
        links[key] = SerialLink(
            port, baudrate=baud, device=f"{driver} controller", timeout_s=timeout
        )
    common = dict(
        link=links[key],
        timeout_s=timeout,
        move_timeout_s=_get(t, "move_timeout_s", where, float, 60.0),
        poll_s=_get(t, "poll_s", where, float, 0.05),
        settle_s=_get(t, "settle_s", where, float, 0.0),
        retries=_get(t, "retries", where, int, 2),
        home_on_open=_get(t, "home_on_open", where, bool, False),
        zero_offset=_get(t, f"zero_offset_{suffix}", where, float, 0.0),
        tolerance=_get(t, f"tolerance_{suffix}", where, float, None),
    )
    try:
        if driver == "zaber":
            from ..devices.zaber import ZaberLinearStage, ZaberRotationStage

            cls = ZaberRotationStage if rotary else ZaberLinearStage
            return cls(
                device=_get(t, "device", where, int, 1),
                axis=_get(t, "axis", where, int, 1),
                steps_per_unit=_get(t, f"steps_per_{unit}", where, float, required=True),
                message_ids=_get(t, "message_ids", where, bool, True),
                checksum=_get(t, "checksum", where, bool, False),
                **common,
            )
        from ..devices.grbl import GrblLinearStage, GrblRotationStage

        cls = GrblRotationStage if rotary else GrblLinearStage
        return cls(
            axis=_get(t, "axis", where, str, "X" if rotary else "Z"),
            units_per_unit=_get(t, f"units_per_{unit}", where, float, 1.0),
            home_command=_get(t, "home_command", where, str, "$H"),
            startup_s=_get(t, "startup_s", where, float, 2.5),
            unlock_on_open=_get(t, "unlock_on_open", where, bool, False),
            **common,
        )
    except (TypeError, ValueError) as exc:
        _fail(where, str(exc))


# ----------------------------------------------------------------------------- simulated rigs


def _parse_value(text: str):
    low = text.strip().lower()
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    if low in ("none", "null"):
        return None
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text.strip()


def parse_sim_spec(spec: str) -> dict:
    """``sim:TARGET[,key=value|flag,...]`` → the ``[simulator]`` table it stands for.

    Raises
    ------
    RigConfigError
    """
    if not spec.startswith("sim:"):
        raise RigConfigError(f"{spec!r}: a simulated rig spec starts with 'sim:'")
    parts = [p.strip() for p in spec[4:].split(",")]
    if not parts or not parts[0] or "=" in parts[0]:
        raise RigConfigError(
            f"{spec!r}: expected sim:TARGET[,key=value,...], e.g. sim:tablet,pitch=0.5"
        )
    table: dict[str, Any] = {"target": parts[0]}
    for p in parts[1:]:
        if not p:
            continue
        if "=" in p:
            k, v = p.split("=", 1)
            table[k.strip()] = _parse_value(v)
        else:
            table[p] = True
    return table


def _pair(v, what: str, where: str, kind=float):
    """(a, b) from ``"AxB"`` or a two-item list."""
    try:
        items = v.lower().split("x") if isinstance(v, str) else list(v)
        if len(items) != 2:
            raise ValueError
        return tuple(kind(x) for x in items)
    except (TypeError, ValueError, AttributeError):
        _fail(where, f"{what} {v!r}: expected AxB (e.g. 216x216) or a list of two numbers")


def sim_config(table: Mapping, where: str):
    from ..simulator import Optics, SimulationConfig, profile_optics

    cfg_fields = {f.name for f in dataclasses.fields(SimulationConfig)} - {"optics"}
    opt_fields = {f.name for f in dataclasses.fields(Optics)}
    allowed = sorted(cfg_fields | opt_fields | set(_SIM_ALIASES) | set(_SIM_FLAGS) | {"delay_s"})
    cfg_kw: dict[str, Any] = {}
    opt_kw: dict[str, Any] = {}
    delay = 0.0
    for k, v in table.items():
        if k in _SIM_FLAGS:
            if v is not True:
                _fail(where, f"{k} is a flag (no value)")
            k, v = _SIM_FLAGS[k]
        k = _SIM_ALIASES.get(k, k)
        if k == "delay_s":
            delay = float(v)
        elif k == "image_shape" and v is not None:
            cfg_kw[k] = _pair(v, "shape", where, int)
        elif k == "tablet_size_mm" and v is not None:
            cfg_kw[k] = _pair(v, "tablet_size", where, float)
        elif k in cfg_fields:
            cfg_kw[k] = v
        elif k in opt_fields:
            opt_kw[k] = v
        else:
            near = difflib.get_close_matches(str(k), allowed, n=1)
            _fail(
                where,
                f"unknown simulator setting {k!r}"
                + (f" (did you mean {near[0]!r}?)" if near else "")
                + f"; allowed: {', '.join(allowed)}",
            )
    if "target" not in cfg_kw:
        _fail(where, "missing the simulated target (sim:TARGET, or target = ... in [simulator])")
    try:
        optics = profile_optics(cfg_kw.get("rig_profile", "ideal"), **opt_kw)
        cfg = SimulationConfig(**cfg_kw, optics=optics)
    except (TypeError, ValueError) as exc:
        _fail(where, str(exc))
    return cfg, delay
