"""The GenICam camera's feature tree: the settings written when it opens (pixel format,
binning, region, exposure, gain, black level, named features, packet size, trigger) and the
values read back for the manifest.  A mixin of :class:`~.genicam.GenICamCamera`: its methods
run on the camera's worker thread and use the camera's ``_cam``, ``_dev``, ``_ar`` (Aravis),
``_want`` and ``_err``.
"""

from __future__ import annotations

from typing import Any

from .errors import DeviceError

__all__ = ["GenICamFeatures"]


class GenICamFeatures:
    """Writing and reading a GenICam camera's features (a mixin of GenICamCamera)."""

    def _configure(self) -> None:
        cam, ar = self._cam, self._ar
        from gi.repository import GLib

        def refuse(what: str, exc) -> DeviceError:
            return self._err(
                DeviceError, f"the camera refused {what}: {getattr(exc, 'message', exc)}"
            )

        available = list(cam.dup_available_pixel_formats_as_strings() or [])
        if self.pixel_format not in available:
            raise self._err(
                DeviceError,
                f"pixel_format {self.pixel_format} is not offered by "
                f"this camera; it offers {', '.join(available) or 'none'}",
            )
        try:
            cam.set_pixel_format_from_string(self.pixel_format)
        except GLib.Error as exc:
            raise refuse(f"pixel format {self.pixel_format}", exc) from None
        self._format_code = int(cam.get_pixel_format())
        if self.binning is not None:
            try:
                cam.set_binning(int(self.binning), int(self.binning))
            except GLib.Error as exc:
                raise refuse(f"binning {self.binning}", exc) from None
        if any(v is not None for v in self.region.values()):
            x, y, w, h = cam.get_region()
            r = self.region
            want = (
                r["offset_x"] if r["offset_x"] is not None else x,
                r["offset_y"] if r["offset_y"] is not None else y,
                r["width"] if r["width"] is not None else w,
                r["height"] if r["height"] is not None else h,
            )
            try:
                cam.set_region(*[int(v) for v in want])
            except GLib.Error as exc:
                raise refuse(f"region {want}", exc) from None
            got = tuple(int(v) for v in cam.get_region())
            if got != tuple(int(v) for v in want):
                raise self._err(
                    DeviceError,
                    f"asked for region x={want[0]} y={want[1]} "
                    f"{want[2]}x{want[3]}, the camera set x={got[0]} y={got[1]} "
                    f"{got[2]}x{got[3]} (steps and limits: reliefscan devices)",
                )
        if self._want["exposure_ms"] is not None:
            if cam.is_exposure_auto_available():
                cam.set_exposure_time_auto(ar.Auto.OFF)
            self._set_exposure(self._want["exposure_ms"])
        if self._want["gain"] is not None:
            if cam.is_gain_auto_available():
                cam.set_gain_auto(ar.Auto.OFF)
            self._set_gain(self._want["gain"])
        if self._want["black_level"] is not None:
            if not cam.is_black_level_available():
                raise self._err(DeviceError, "black_level: the camera has no BlackLevel feature")
            try:
                cam.set_black_level(float(self._want["black_level"]))
            except GLib.Error as exc:
                raise refuse(f"black level {self._want['black_level']}", exc) from None
        for name, value in self.features.items():
            self._set_feature(name, value)
        if cam.is_gv_device() and self.packet_size is not None:
            try:
                if self.packet_size == "auto":
                    cam.gv_auto_packet_size()
                else:
                    cam.gv_set_packet_size(int(self.packet_size))
            except GLib.Error as exc:
                raise refuse(f"packet size {self.packet_size}", exc) from None
        cam.set_acquisition_mode(ar.AcquisitionMode.CONTINUOUS)
        if self.trigger == "software":
            if not cam.is_software_trigger_supported():
                raise self._err(
                    DeviceError,
                    "trigger = 'software': the camera has no software "
                    "trigger (TriggerSoftware); use trigger = 'off'",
                )
            cam.set_trigger("Software")
        else:
            cam.clear_triggers()
        x, y, w, h = cam.get_region()
        self._shape = (int(h), int(w))
        self._exposure_ms = (
            cam.get_exposure_time() / 1000.0 if cam.is_exposure_time_available() else None
        )
        self._gain = cam.get_gain() if cam.is_gain_available() else None

    def _set_exposure(self, ms: float) -> None:
        from gi.repository import GLib

        cam = self._cam
        if not cam.is_exposure_time_available():
            raise self._err(DeviceError, "exposure_ms: the camera has no ExposureTime feature")
        lo, hi = cam.get_exposure_time_bounds()
        us = float(ms) * 1000.0
        if not (lo <= us <= hi):
            raise self._err(
                DeviceError,
                f"exposure {ms:g} ms is outside the camera's range {lo / 1000:g}-{hi / 1000:g} ms",
            )
        try:
            cam.set_exposure_time(us)
        except GLib.Error as exc:
            raise self._err(
                DeviceError, f"the camera refused exposure {ms:g} ms: {exc.message}"
            ) from None
        self._exposure_ms = cam.get_exposure_time() / 1000.0

    def _set_gain(self, gain: float) -> None:
        from gi.repository import GLib

        cam = self._cam
        if not cam.is_gain_available():
            raise self._err(DeviceError, "gain: the camera has no Gain feature")
        lo, hi = cam.get_gain_bounds()
        if not (lo <= float(gain) <= hi):
            raise self._err(
                DeviceError, f"gain {gain:g} is outside the camera's range {lo:g}-{hi:g}"
            )
        try:
            cam.set_gain(float(gain))
        except GLib.Error as exc:
            raise self._err(
                DeviceError, f"the camera refused gain {gain:g}: {exc.message}"
            ) from None
        self._gain = cam.get_gain()

    def _set_feature(self, name: str, value) -> None:
        from gi.repository import GLib

        cam = self._cam
        if not cam.is_feature_available(name):
            raise self._err(DeviceError, f"features.{name}: the camera has no such feature")
        try:
            if isinstance(value, bool):
                cam.set_boolean(name, value)
            elif isinstance(value, int):
                cam.set_integer(name, value)
            elif isinstance(value, float):
                cam.set_float(name, value)
            elif isinstance(value, str):
                cam.set_string(name, value)
            else:
                raise self._err(
                    DeviceError,
                    f"features.{name} = {value!r}: expected a boolean, number or string",
                )
        except GLib.Error as exc:
            raise self._err(
                DeviceError, f"the camera refused {name} = {value!r}: {exc.message}"
            ) from None

    def _feature(self, name: str):
        """A feature's value as the camera reports it, or None where it has none."""
        from gi.repository import GLib

        cam = self._cam
        try:
            if not cam.is_feature_available(name):
                return None
            node, ar = self._dev.get_feature(name), self._ar
            if isinstance(node, ar.GcBoolean):
                return bool(cam.get_boolean(name))
            if isinstance(node, (ar.GcEnumeration, ar.GcString)):
                return cam.get_string(name)
            if isinstance(node, ar.GcFloat):
                return float(cam.get_float(name))
            if isinstance(node, ar.GcInteger):
                return int(cam.get_integer(name))
            for get in (cam.get_float, cam.get_integer, cam.get_string):  # converters and such
                try:
                    return get(name)
                except GLib.Error:
                    pass
            return None
        except (GLib.Error, TypeError):
            return None

    def _read_info(self) -> dict:
        cam = self._cam
        info = {
            "vendor": cam.get_vendor_name(),
            "model": cam.get_model_name(),
            "serial": cam.get_device_serial_number(),
            "id": cam.get_device_id(),
            "protocol": "GigEVision"
            if cam.is_gv_device()
            else ("USB3Vision" if cam.is_uv_device() else "other"),
        }
        for key, names in (
            ("firmware", ("DeviceFirmwareVersion", "DeviceVersion")),
            ("manufacturer_info", ("DeviceManufacturerInfo",)),
        ):
            for n in names:
                v = self._feature(n)
                if v not in (None, ""):
                    info[key] = v
                    break
        if cam.is_gv_device():
            try:
                info["address"] = self._dev.get_device_address().to_string()
            except Exception:  # pragma: no cover - address not reported
                pass
        return {k: v for k, v in info.items() if v not in (None, "")}

    def _read_features(self) -> dict:
        cam = self._cam
        x, y, w, h = cam.get_region()
        out: dict[str, Any] = {
            "width": int(w),
            "height": int(h),
            "offset_x": int(x),
            "offset_y": int(y),
        }
        if cam.is_exposure_time_available():
            out["exposure_ms"] = round(cam.get_exposure_time() / 1000.0, 9)
        if cam.is_gain_available():
            out["gain"] = float(cam.get_gain())
        if cam.is_black_level_available():
            out["black_level"] = float(cam.get_black_level())
        if cam.is_binning_available():
            out["binning"] = list(cam.get_binning())
        for key, name in (
            ("temperature_c", "DeviceTemperature"),
            ("sensor_width", "SensorWidth"),
            ("sensor_height", "SensorHeight"),
        ):
            v = self._feature(name)
            if v is not None:
                out[key] = v
        if self.features:
            out["features"] = {n: self._feature(n) for n in self.features}
        return out
