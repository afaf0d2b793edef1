"""A rig: the devices of the scanner, its geometry, and how to open it from a file or a spec.

``open_rig(source)`` opens every device and returns a :class:`Rig`, a context
manager that closes them again::

    from acquisition.capture import open_rig, run_scan

    with open_rig("rig.toml") as rig:          # or open_rig("sim:tablet,pitch=0.5")
        run_scan(rig, None, "scan_folder", progress=print)

``source`` is a rig file (TOML, format in ACQUISITION.md) or ``sim:TARGET`` with
optional comma-separated settings, e.g. ``sim:tablet``,
``sim:mouseball,pitch=0.1,azimuths=8,no_color,periods=3,seed=2``: the simulated
rig of ``reliefscan simulate`` (same scenes, exposure, azimuths, periods and
frame keys, so the same frames).  Simulator settings: every field of
:class:`~acquisition.simulator.SimulationConfig` and
:class:`~acquisition.simulator.Optics`, plus the short names ``pitch``,
``azimuths``, ``periods``, ``finest``, ``noise``, ``dark``, ``step``,
``delay`` (seconds per capture), ``shape`` (camera ROWSxCOLS), ``tablet_size``
(WxH mm), ``profile`` (a rig profile of :data:`~acquisition.simulator.RIG_PROFILES`, e.g.
``sim:tablet,profile=realistic``; the other settings apply on top of it) and the flags
``no_color``, ``no_fringes``, ``no_shadows``.
"""

from __future__ import annotations

import dataclasses
import difflib
import os
from pathlib import Path
from typing import Any, Mapping

from ..devices.base import Camera, ElevationStage, Projector, RotationStage
from ..devices.errors import RigConfigError
from ..scan import Response
from .plan import Plan, PlanError

__all__ = ["Rig", "open_rig", "load_rig_file", "parse_sim_spec"]

_TOP_KEYS = ("name", "geometry", "background", "calibration_object", "camera", "projector",
             "stage", "elevation", "plan", "metadata", "simulator")
_SIM_ALIASES = {"pitch": "pixel_pitch_mm", "azimuths": "n_azimuths", "periods": "n_periods",
                "finest": "finest_period_mm", "noise": "noise_sigma", "dark": "n_dark",
                "step": "true_step_deg", "delay": "delay_s", "averaging": "exposures_averaged",
                "shape": "image_shape", "tablet_size": "tablet_size_mm", "profile": "rig_profile"}
_SIM_FLAGS = {"no_color": ("color", False), "no_fringes": ("fringes", False),
              "no_shadows": ("shadows", False)}


class Rig:
    """The scanner: devices plus geometry.  Use as a context manager (closes the devices).

    Attributes
    ----------
    camera : Camera
    projector : Projector
    stage : RotationStage
    elevation : ElevationStage or None
    pixel_pitch_mm : float
        χ, the lateral sampling on the object.
    polar_angle_deg : float
        θ of the projector.
    azimuths_deg : tuple of float
        The azimuths scanned when the plan names none.
    background_reflectance : float
    calibration_height_mm : float or None
        Height of the flat calibration object.
    default_plan : Plan or None
        The rig's plan defaults (the rig file's ``[plan]``; for a simulated rig,
        the plan of ``reliefscan simulate``).
    metadata : dict
        Manifest metadata defaults.
    needs_operator : bool
        True when a person must change what lies under the camera.
    source : str
        The rig file or spec it was opened from.
    """

    def __init__(self, *, camera: Camera, projector: Projector, stage: RotationStage,
                 elevation: ElevationStage | None = None, pixel_pitch_mm: float,
                 polar_angle_deg: float, azimuths_deg, background_reflectance: float = 1.0,
                 calibration_height_mm: float | None = None, default_plan: Plan | None = None,
                 metadata: Mapping[str, Any] | None = None, name: str = "",
                 source: str = "", settings: Mapping[str, Any] | None = None, bench=None):
        self.camera, self.projector, self.stage, self.elevation = camera, projector, stage, \
            elevation
        self.pixel_pitch_mm = float(pixel_pitch_mm)
        self.polar_angle_deg = float(polar_angle_deg)
        self.azimuths_deg = tuple(float(a) for a in azimuths_deg)
        self.background_reflectance = float(background_reflectance)
        self.calibration_height_mm = (float(calibration_height_mm)
                                      if calibration_height_mm is not None else None)
        self.default_plan = default_plan
        self.metadata = dict(metadata or {})
        self.name = name
        self.source = source
        self.settings = dict(settings or {})
        self.bench = bench
        self._open: list = []

    @property
    def needs_operator(self) -> bool:
        return self.bench is None

    @property
    def phase_increases(self) -> str:
        return getattr(self.projector, "phase_increases", "toward_light")

    @property
    def devices(self) -> list:
        return [d for d in (self.stage, self.elevation, self.projector, self.camera)
                if d is not None]

    def open(self) -> "Rig":
        """Open every device (stage first, camera last); on failure close those opened."""
        try:
            for d in self.devices:
                if d not in self._open:
                    d.open()
                    self._open.append(d)
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        """Close the devices in reverse order; one that fails to close does not stop the rest."""
        while self._open:
            d = self._open.pop()
            try:
                d.close()
            except Exception:
                pass

    def set_scene(self, scene: str) -> None:
        """What lies under the camera changes: the simulated rig swaps it; a real one has done
        so through the operator already."""
        if self.bench is not None:
            self.bench.set_scene(scene)

    def describe(self) -> dict:
        """What to record with a scan: the source and every device's settings."""
        out = {"name": self.name, "source": self.source,
               "camera": self.camera.describe(), "projector": self.projector.describe(),
               "stage": self.stage.describe()}
        if self.elevation is not None:
            out["elevation"] = self.elevation.describe()
        if self.bench is not None and self.settings.get("simulator"):
            out["simulator"] = self.settings["simulator"]
        return out

    def __enter__(self) -> "Rig":
        return self.open()

    def __exit__(self, *exc) -> bool:
        self.close()
        return False

    def __repr__(self) -> str:
        return (f"Rig({self.source!r}: {self.camera.name}, {self.projector.name}, "
                f"{self.stage.name})")


# ----------------------------------------------------------------------------- parsing helpers

def _fail(where: str, message: str):
    raise RigConfigError(f"{where}: {message}")


def _check_keys(table: Mapping, allowed, where: str) -> None:
    if not isinstance(table, Mapping):
        _fail(where, f"expected a table, found {table!r}")
    for k in table:
        if k not in allowed:
            near = difflib.get_close_matches(str(k), list(allowed), n=1)
            _fail(where, f"unknown key {k!r}" + (f" (did you mean {near[0]!r}?)" if near else "")
                  + f"; allowed: {', '.join(allowed)}")


def _get(table: Mapping, key: str, where: str, kind, default=None, required=False):
    if key not in table:
        if required:
            _fail(where, f"missing {key!r}")
        return default
    v = table[key]
    ok = {float: lambda x: isinstance(x, (int, float)) and not isinstance(x, bool),
          int: lambda x: isinstance(x, int) and not isinstance(x, bool),
          bool: lambda x: isinstance(x, bool), str: lambda x: isinstance(x, str),
          "port": lambda x: isinstance(x, (str, int)) and not isinstance(x, bool)}[kind](v)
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
        return Response(table.get("type", "linear"), table.get("gamma"),
                        tuple(table["table"]) if "table" in table else None)
    except (ValueError, TypeError) as exc:
        _fail(where, f"response: {exc}")


# ----------------------------------------------------------------------------- drivers

_CAMERA_KEYS = ("driver", "device", "width", "height", "bit_depth", "response", "exposure_ms",
                "gain", "exposure_units", "flush_frames", "timeout_s", "backend", "convert_rgb")
_GENICAM_KEYS = ("driver", "device", "pixel_format", "bit_depth", "response", "exposure_ms",
                 "gain", "black_level", "trigger", "flush_frames", "buffers", "timeout_s",
                 "retries", "width", "height", "offset_x", "offset_y", "binning", "packet_size",
                 "features")
_PROJECTOR_KEYS = ("driver", "display", "width", "height", "mm_per_pixel", "fringe_axis",
                   "fringe_sign", "gamma", "phase_increases", "settle_s", "windowed", "verify")
# stand-ins for a dry run with a real camera (or a test against an emulated one): they show
# and move nothing, and record what they were asked
_SIM_PROJECTOR_KEYS = ("driver", "phase_increases")
_SIM_STAGE_KEYS = ("driver",)
_ZABER_KEYS = ("driver", "port", "baudrate", "device", "axis", "steps_per_degree", "steps_per_mm",
               "zero_offset_deg", "zero_offset_mm", "timeout_s", "move_timeout_s", "poll_s",
               "settle_s", "retries", "message_ids", "checksum", "home_on_open",
               "tolerance_deg", "tolerance_mm")
_GRBL_KEYS = ("driver", "port", "baudrate", "axis", "units_per_degree", "units_per_mm",
              "zero_offset_deg", "zero_offset_mm", "timeout_s", "move_timeout_s", "poll_s",
              "settle_s", "retries", "home_command", "startup_s", "unlock_on_open",
              "home_on_open", "tolerance_deg", "tolerance_mm")


def _make_genicam(t: Mapping, where: str) -> Camera:
    _check_keys(t, _GENICAM_KEYS, where)
    from ..devices.genicam import GenICamCamera

    kw: dict[str, Any] = {}
    for k, kind in (("pixel_format", str), ("bit_depth", int), ("exposure_ms", float),
                    ("gain", float), ("black_level", float), ("trigger", str),
                    ("flush_frames", int), ("buffers", int), ("timeout_s", float),
                    ("retries", int), ("width", int), ("height", int), ("offset_x", int),
                    ("offset_y", int), ("binning", int)):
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
                isinstance(v, (bool, int, float, str)) for v in f.values()):
            _fail(where, "features: expected a table of GenICam feature = value (boolean, "
                         'number or string), e.g. {ReverseX = false, LUTEnable = false}')
        kw["features"] = dict(f)
    device = _get(t, "device", where, "port", None)
    try:
        return GenICamCamera(None if device is None else str(device),
                             response=_response(t.get("response"), where), **kw)
    except (TypeError, ValueError) as exc:
        _fail(where, str(exc).replace("genicam camera: ", ""))


def _make_camera(t: Mapping, where: str) -> Camera:
    driver = _get(t, "driver", where, str, required=True)
    if driver == "genicam":
        return _make_genicam(t, where)
    if driver != "opencv":
        _fail(where, f"driver {driver!r}: expected 'genicam' (GigE Vision / USB3 Vision "
                     "through Aravis) or 'opencv' (or a [simulator] rig)")
    _check_keys(t, _CAMERA_KEYS, where)
    from ..devices.opencv_camera import OpenCVCamera

    kw = {k: t[k] for k in ("width", "height", "bit_depth", "exposure_ms", "gain",
                            "exposure_units", "flush_frames", "timeout_s", "backend",
                            "convert_rgb") if k in t}
    try:
        return OpenCVCamera(_get(t, "device", where, "port", 0),
                            response=_response(t.get("response"), where), **kw)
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
        _fail(where, f"driver {driver!r}: expected 'window' (a full-screen pygame window) or "
                     "'simulated' (shows nothing: a dry run)")
    _check_keys(t, _PROJECTOR_KEYS, where)
    from ..devices.projector_window import WindowProjector

    size = (int(t["width"]), int(t["height"])) if "width" in t and "height" in t else None
    kw = {k: t[k] for k in ("display", "mm_per_pixel", "fringe_axis", "fringe_sign", "gamma",
                            "phase_increases", "settle_s", "windowed", "verify") if k in t}
    if kw.get("phase_increases", "toward_light") not in ("toward_light", "away_from_light"):
        _fail(where, f"phase_increases {kw['phase_increases']!r}: expected 'toward_light' or "
                     "'away_from_light'")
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
            _fail(where, "driver 'simulated': only the rotation stage has a simulated stand-in; "
                         "leave [elevation] out")
        _check_keys(t, _SIM_STAGE_KEYS, where)
        from ..devices.simulated import SimulatedStage

        return SimulatedStage()
    if driver == "zaber":
        _check_keys(t, _ZABER_KEYS, where)
    elif driver == "grbl":
        _check_keys(t, _GRBL_KEYS, where)
    else:
        _fail(where, f"driver {driver!r}: expected 'zaber' or 'grbl' (or 'simulated', which "
                     "moves nothing: a dry run)")
    port = str(_get(t, "port", where, "port", required=True))
    baud = _get(t, "baudrate", where, int, 115200)
    timeout = _get(t, "timeout_s", where, float, 1.0)
    key = (driver, port)
    if key not in links:
        links[key] = SerialLink(port, baudrate=baud, device=f"{driver} controller",
                                timeout_s=timeout)
    common = dict(link=links[key], timeout_s=timeout,
                  move_timeout_s=_get(t, "move_timeout_s", where, float, 60.0),
                  poll_s=_get(t, "poll_s", where, float, 0.05),
                  settle_s=_get(t, "settle_s", where, float, 0.0),
                  retries=_get(t, "retries", where, int, 2),
                  home_on_open=_get(t, "home_on_open", where, bool, False),
                  zero_offset=_get(t, f"zero_offset_{suffix}", where, float, 0.0),
                  tolerance=_get(t, f"tolerance_{suffix}", where, float, None))
    try:
        if driver == "zaber":
            from ..devices.zaber import ZaberLinearStage, ZaberRotationStage

            cls = ZaberRotationStage if rotary else ZaberLinearStage
            return cls(device=_get(t, "device", where, int, 1), axis=_get(t, "axis", where, int, 1),
                       steps_per_unit=_get(t, f"steps_per_{unit}", where, float, required=True),
                       message_ids=_get(t, "message_ids", where, bool, True),
                       checksum=_get(t, "checksum", where, bool, False), **common)
        from ..devices.grbl import GrblLinearStage, GrblRotationStage

        cls = GrblRotationStage if rotary else GrblLinearStage
        return cls(axis=_get(t, "axis", where, str, "X" if rotary else "Z"),
                   units_per_unit=_get(t, f"units_per_{unit}", where, float, 1.0),
                   home_command=_get(t, "home_command", where, str, "$H"),
                   startup_s=_get(t, "startup_s", where, float, 2.5),
                   unlock_on_open=_get(t, "unlock_on_open", where, bool, False), **common)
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
        raise RigConfigError(f"{spec!r}: expected sim:TARGET[,key=value,...], e.g. "
                             "sim:tablet,pitch=0.5")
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


def _sim_config(table: Mapping, where: str):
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
            _fail(where, f"unknown simulator setting {k!r}"
                  + (f" (did you mean {near[0]!r}?)" if near else "")
                  + f"; allowed: {', '.join(allowed)}")
    if "target" not in cfg_kw:
        _fail(where, "missing the simulated target (sim:TARGET, or target = ... in [simulator])")
    try:
        optics = profile_optics(cfg_kw.get("rig_profile", "ideal"), **opt_kw)
        cfg = SimulationConfig(**cfg_kw, optics=optics)
    except (TypeError, ValueError) as exc:
        _fail(where, str(exc))
    return cfg, delay


def _simulated_rig(table: Mapping, where: str, source: str, stage=None, name: str = "",
                   plan: Plan | None = None, metadata: Mapping | None = None) -> Rig:
    from ..devices.simulated import build_simulated
    from ..simulator.scan import simulation_plan

    cfg, delay = _sim_config(table, where)
    setup = build_simulated(cfg, delay_s=delay, stage=stage)
    default = simulation_plan(cfg, setup.azimuths_deg, setup.periods_mm)  # simulate's frames
    meta = {"object": f"simulated {cfg.target}", "operator": "reliefscan simulator"}
    meta.update(metadata or {})
    return Rig(camera=setup.camera, projector=setup.projector, stage=setup.stage,
               pixel_pitch_mm=setup.pixel_pitch_mm, polar_angle_deg=setup.polar_angle_deg,
               azimuths_deg=setup.azimuths_deg,
               background_reflectance=setup.background_reflectance,
               calibration_height_mm=setup.calibration_height_mm,
               default_plan=plan.merged(default) if plan is not None else default,
               metadata=meta, name=name or f"simulated {cfg.target}", source=source,
               settings={"simulator": dict(table)}, bench=setup.bench)


# ----------------------------------------------------------------------------- rig files

def load_rig_file(path: str | os.PathLike) -> dict:
    """Parse a rig TOML file into a dict (no devices opened)."""
    from .plan import _toml_load

    path = Path(path)
    try:
        return _toml_load(path)
    except PlanError as exc:  # same messages, but it is a rig file
        raise RigConfigError(str(exc)) from None


def _rig_from_table(data: Mapping, where: str, source: str) -> Rig:
    _check_keys(data, _TOP_KEYS, where)
    name = _get(data, "name", where, str, "")
    plan = None
    if "plan" in data:
        try:
            plan = Plan.from_dict(data["plan"], where=f"{where} [plan]")
        except PlanError as exc:
            raise RigConfigError(str(exc)) from None
    metadata = data.get("metadata", {})
    if not isinstance(metadata, Mapping):
        _fail(f"{where} [metadata]", "expected a table")
    links: dict = {}

    if "simulator" in data:
        for section in ("geometry", "camera", "projector"):
            t = data.get(section)
            if t is not None and not (section != "geometry" and t.get("driver") == "simulated"
                                      and len(t) == 1):
                _fail(f"{where} [{section}]", "a [simulator] rig takes its camera, projector and "
                      "geometry from the simulator; leave this section out")
        stage = None
        st = data.get("stage")
        if st is not None and st.get("driver") != "simulated":
            stage = _make_axis(st, f"{where} [stage]", True, links)
        return _simulated_rig(data["simulator"], f"{where} [simulator]", source, stage=stage,
                              name=name, plan=plan, metadata=metadata)

    for section in ("geometry", "camera", "projector", "stage"):
        if section not in data:
            _fail(where, f"missing section [{section}]")
    g = data["geometry"]
    gw = f"{where} [geometry]"
    _check_keys(g, ("pixel_pitch_mm", "polar_angle_deg", "azimuths_deg", "n_azimuths"), gw)
    pitch = _get(g, "pixel_pitch_mm", gw, float, required=True)
    polar = _get(g, "polar_angle_deg", gw, float, required=True)
    if "azimuths_deg" in g:
        az = g["azimuths_deg"]
        if not isinstance(az, list):
            _fail(gw, "azimuths_deg: expected a list of degrees")
    else:
        n = _get(g, "n_azimuths", gw, int, 12)
        az = [round(360.0 * k / n, 6) for k in range(n)]
    bg = data.get("background", {})
    _check_keys(bg, ("reflectance",), f"{where} [background]")
    cal = data.get("calibration_object", {})
    _check_keys(cal, ("height_mm",), f"{where} [calibration_object]")
    try:
        from ..scan import Geometry

        Geometry(pitch, 1, 1, polar, tuple(az))
    except ValueError as exc:
        _fail(gw, str(exc).replace("Geometry: ", ""))
    camera = _make_camera(data["camera"], f"{where} [camera]")
    projector = _make_projector(data["projector"], f"{where} [projector]")
    stage = _make_axis(data["stage"], f"{where} [stage]", True, links)
    elevation = (_make_axis(data["elevation"], f"{where} [elevation]", False, links)
                 if "elevation" in data else None)
    return Rig(camera=camera, projector=projector, stage=stage, elevation=elevation,
               pixel_pitch_mm=pitch, polar_angle_deg=polar, azimuths_deg=az,
               background_reflectance=_get(bg, "reflectance", f"{where} [background]", float, 1.0),
               calibration_height_mm=_get(cal, "height_mm", f"{where} [calibration_object]",
                                          float, None),
               default_plan=plan, metadata=metadata, name=name, source=source,
               settings=dict(data))


def open_rig(source: str | os.PathLike | Mapping, *, open_devices: bool = True) -> Rig:
    """Build the rig described by ``source`` and open its devices.

    Parameters
    ----------
    source : str, path or dict
        A rig TOML file, ``sim:TARGET[,key=value,...]``, or the parsed rig table.
    open_devices : bool
        Open the devices now (default); with False, call ``rig.open()`` (or use
        ``with``) later.

    Returns
    -------
    Rig
        A context manager; leaving it closes the devices.

    Raises
    ------
    RigConfigError
        The file or spec is invalid (the message names the key).
    DeviceNotAvailable, DeviceError
        A device cannot be opened.
    """
    if isinstance(source, Mapping):
        rig = _rig_from_table(source, "rig", "(table)")
    else:
        text = os.fspath(source)
        if text.startswith("sim:"):
            rig = _simulated_rig(parse_sim_spec(text), text, text)
        else:
            rig = _rig_from_table(load_rig_file(text), text, text)
    return rig.open() if open_devices else rig
