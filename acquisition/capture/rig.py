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

import os
from pathlib import Path
from typing import Any, Mapping

from ..devices.base import Camera, ElevationStage, Projector, RotationStage
from ..devices.errors import RigConfigError
from .plan import Plan, PlanError
from .rig_config import (
    _check_keys,
    _fail,
    _get,
    _make_axis,
    _make_camera,
    _make_projector,
    parse_sim_spec,
    sim_config,
)

__all__ = ["Rig", "open_rig", "load_rig_file", "parse_sim_spec"]

_TOP_KEYS = (
    "name",
    "geometry",
    "background",
    "calibration_object",
    "camera",
    "projector",
    "stage",
    "elevation",
    "plan",
    "metadata",
    "simulator",
)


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
    calibration_edge_regions : tuple of (row0, row1, col0, col1)
        Pixel windows of the calibration object's frames that each hold one printed slanted
        edge (the rig file's ``calibration_object.edge_regions_px``; the manifest records
        them, and ``reconstruct`` measures the camera PSF on them); empty: none.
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

    def __init__(
        self,
        *,
        camera: Camera,
        projector: Projector,
        stage: RotationStage,
        elevation: ElevationStage | None = None,
        pixel_pitch_mm: float,
        polar_angle_deg: float,
        azimuths_deg,
        background_reflectance: float = 1.0,
        calibration_height_mm: float | None = None,
        default_plan: Plan | None = None,
        calibration_edge_regions=(),
        metadata: Mapping[str, Any] | None = None,
        name: str = "",
        source: str = "",
        settings: Mapping[str, Any] | None = None,
        bench=None,
    ):
        self.camera, self.projector, self.stage, self.elevation = (
            camera,
            projector,
            stage,
            elevation,
        )
        self.pixel_pitch_mm = float(pixel_pitch_mm)
        self.polar_angle_deg = float(polar_angle_deg)
        self.azimuths_deg = tuple(float(a) for a in azimuths_deg)
        self.background_reflectance = float(background_reflectance)
        self.calibration_height_mm = (
            float(calibration_height_mm) if calibration_height_mm is not None else None
        )
        self.calibration_edge_regions = tuple(
            tuple(int(v) for v in r) for r in calibration_edge_regions or ()
        )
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
        return [
            d for d in (self.stage, self.elevation, self.projector, self.camera) if d is not None
        ]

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
        out = {
            "name": self.name,
            "source": self.source,
            "camera": self.camera.describe(),
            "projector": self.projector.describe(),
            "stage": self.stage.describe(),
        }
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
        return f"Rig({self.source!r}: {self.camera.name}, {self.projector.name}, {self.stage.name})"


def _simulated_rig(
    table: Mapping,
    where: str,
    source: str,
    stage=None,
    name: str = "",
    plan: Plan | None = None,
    metadata: Mapping | None = None,
) -> Rig:
    from ..devices.simulated import build_simulated
    from ..simulator.scan import simulation_plan

    cfg, delay = sim_config(table, where)
    setup = build_simulated(cfg, delay_s=delay, stage=stage)
    default = simulation_plan(cfg, setup.azimuths_deg, setup.periods_mm)  # simulate's frames
    meta = {"object": f"simulated {cfg.target}", "operator": "reliefscan simulator"}
    meta.update(metadata or {})
    return Rig(
        camera=setup.camera,
        projector=setup.projector,
        stage=setup.stage,
        pixel_pitch_mm=setup.pixel_pitch_mm,
        polar_angle_deg=setup.polar_angle_deg,
        azimuths_deg=setup.azimuths_deg,
        background_reflectance=setup.background_reflectance,
        calibration_height_mm=setup.calibration_height_mm,
        calibration_edge_regions=setup.calibration_edge_regions,
        default_plan=plan.merged(default) if plan is not None else default,
        metadata=meta,
        name=name or f"simulated {cfg.target}",
        source=source,
        settings={"simulator": dict(table)},
        bench=setup.bench,
    )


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
            if t is not None and not (
                section != "geometry" and t.get("driver") == "simulated" and len(t) == 1
            ):
                _fail(
                    f"{where} [{section}]",
                    "a [simulator] rig takes its camera, projector and "
                    "geometry from the simulator; leave this section out",
                )
        stage = None
        st = data.get("stage")
        if st is not None and st.get("driver") != "simulated":
            stage = _make_axis(st, f"{where} [stage]", True, links)
        return _simulated_rig(
            data["simulator"],
            f"{where} [simulator]",
            source,
            stage=stage,
            name=name,
            plan=plan,
            metadata=metadata,
        )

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
    _check_keys(cal, ("height_mm", "edge_regions_px"), f"{where} [calibration_object]")
    edges = cal.get("edge_regions_px", [])
    if not (
        isinstance(edges, list)
        and all(
            isinstance(r, list)
            and len(r) == 4
            and all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in r)
            and r[0] < r[1]
            and r[2] < r[3]
            for r in edges
        )
    ):
        _fail(
            f"{where} [calibration_object]",
            f"edge_regions_px = {edges!r}: expected a list "
            "of [row0, row1, col0, col1] pixel windows (integers, row0 < row1, col0 < col1)",
        )
    try:
        from ..scan import Geometry

        Geometry(pitch, 1, 1, polar, tuple(az))
    except ValueError as exc:
        _fail(gw, str(exc).replace("Geometry: ", ""))
    camera = _make_camera(data["camera"], f"{where} [camera]")
    projector = _make_projector(data["projector"], f"{where} [projector]")
    stage = _make_axis(data["stage"], f"{where} [stage]", True, links)
    elevation = (
        _make_axis(data["elevation"], f"{where} [elevation]", False, links)
        if "elevation" in data
        else None
    )
    return Rig(
        camera=camera,
        projector=projector,
        stage=stage,
        elevation=elevation,
        pixel_pitch_mm=pitch,
        polar_angle_deg=polar,
        azimuths_deg=az,
        background_reflectance=_get(bg, "reflectance", f"{where} [background]", float, 1.0),
        calibration_height_mm=_get(cal, "height_mm", f"{where} [calibration_object]", float, None),
        calibration_edge_regions=edges,
        default_plan=plan,
        metadata=metadata,
        name=name,
        source=source,
        settings=dict(data),
    )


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
