"""Device interfaces of the rig and their drivers.

Interfaces (:mod:`.base`): :class:`Camera`, :class:`Projector` (the light),
:class:`RotationStage`, :class:`ElevationStage`, and the :class:`Pattern` a
projector shows.  Errors (:mod:`.errors`): :class:`DeviceError` and its
subclasses, :class:`RigConfigError`.

Drivers, imported on first use so that importing this package needs no
hardware library:

============================  =====================  ==============================
driver                        module                 needs
============================  =====================  ==============================
simulated camera/projector/   :mod:`.simulated`      the simulator (built in)
stage
Zaber ASCII stages            :mod:`.zaber`          pyserial (extra ``stage``)
GRBL stages                   :mod:`.grbl`           pyserial (extra ``stage``)
OpenCV camera                 :mod:`.opencv_camera`  opencv (a dependency)
GenICam camera (Aravis)       :mod:`.genicam`        PyGObject + Aravis 0.8 (extra ``genicam``)
full-screen projector window  :mod:`.projector_window`  pygame (extra ``projector``)
what is attached              :mod:`.discovery`      each section its driver's library
============================  =====================  ==============================

The emulated Zaber and GRBL controllers and Aravis's fake GigE Vision camera, which the
tests run the real drivers against, are test tools: ``tests/emulators.py``.
"""

from .base import (
    COLORS,
    PATTERN_KINDS,
    Camera,
    Device,
    ElevationStage,
    Pattern,
    Projector,
    RotationStage,
    angle_difference,
    average_frames,
)
from .errors import (
    DeviceDisconnected,
    DeviceError,
    DeviceNotAvailable,
    DeviceProtocolError,
    DeviceTimeout,
    RigConfigError,
)

__all__ = [
    "COLORS",
    "PATTERN_KINDS",
    "Camera",
    "Device",
    "ElevationStage",
    "Pattern",
    "Projector",
    "RotationStage",
    "angle_difference",
    "average_frames",
    "DeviceDisconnected",
    "DeviceError",
    "DeviceNotAvailable",
    "DeviceProtocolError",
    "DeviceTimeout",
    "RigConfigError",
    "SimulatedCamera",
    "SimulatedProjector",
    "SimulatedStage",
    "ZaberRotationStage",
    "ZaberLinearStage",
    "GrblRotationStage",
    "GrblLinearStage",
    "OpenCVCamera",
    "GenICamCamera",
    "WindowProjector",
    "SerialLink",
]

_LAZY = {
    "SimulatedCamera": "simulated",
    "SimulatedProjector": "simulated",
    "SimulatedStage": "simulated",
    "ZaberRotationStage": "zaber",
    "ZaberLinearStage": "zaber",
    "GrblRotationStage": "grbl",
    "GrblLinearStage": "grbl",
    "OpenCVCamera": "opencv_camera",
    "GenICamCamera": "genicam",
    "WindowProjector": "projector_window",
    "SerialLink": "serial_link",
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
