"""Corrections upon acquisition (paper Section 2): dark, response, flat-field.

For a frame F of azimuth φ with the white background B of the same azimuth
and the mean dark frame D, all first linearized through the camera response:

    corrected = (F − D) / smooth(B − D) · ρ_bg · cos θ

ρ_bg is the background's reflectance (manifest ``background.reflectance``).
Because the background is a Lambertian plane lit at polar θ, this removes the
light's irradiance and its nonuniformity and leaves the reflectance-normalized
intensity π·f·max(0, n·L): a Lambertian surface of albedo ρ facing the light
reads ρ.  ``smooth`` is a small Gaussian blur: the illumination nonuniformity
is smooth, and blurring keeps the background's own noise out of every frame.

Saturated pixels (raw value at or above ``saturation`` × full scale) are
returned as NaN so that every later stage drops them.

Reading was the cost of a large scan (a 5 Mpx 16-bit PNG takes ~0.03-0.1 s to decode; an
uncompressed TIFF frame is memory-mapped instead, :func:`acquisition.scan.imageio.map_tiff`),
so a stage may announce the frames it will read, in order, with
:meth:`Corrector.prefetch`: a few worker threads then read (decode, or map and fault in)
them and make their flat-fields ahead (OpenCV's decoder releases the GIL) while the stage's
kernels run, at most ``prefetch_depth`` groups ahead so memory stays bounded.  The
correction itself is one Taichi pass per frame (:class:`kernels.corrections.CorrectFrame`:
the response and the saturation test through a table of one value per count, the dark frame,
the flat-field), run where the stage takes the frames, on the thread that launches the
stage's kernels; it equals the numpy computation (:meth:`Corrector.corrected_reference`)
exactly.  :attr:`Corrector.timeline` records when frames were read and how long the stages
waited for them.
"""

from __future__ import annotations

import os
import threading
import time
from collections import deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable, Iterable, Sequence

import cv2
import numpy as np

from kernels.corrections import CorrectFrame, count_table

from ..scan import Frame, Scan

Group = tuple[tuple[Frame, ...], str]
"""Frames read together into one (K, H, W) stack, and their background role."""


@dataclass(frozen=True)
class CorrectionConfig:
    """How raw frames become linear, reflectance-normalized intensities."""

    flatfield_sigma_px: float = 2.0
    """Gaussian σ (pixels) applied to the dark-subtracted white background; 0 = none."""
    saturation: float = 0.998
    """Raw values at or above this fraction of full scale are saturated (→ NaN)."""
    min_background: float = 0.02
    """Background (linear, dark-subtracted) below this fraction of full scale → NaN (no light)."""
    read_workers: int = 0
    """Threads that read (decode or map) announced frames ahead; 0 = one per CPU (at most 4)."""
    prefetch_depth: int = 3
    """Announced frame groups (e.g. the N steps of one period) read ahead at most."""
    # --- camera optics (acquisition/optics.py): off unless a camera PSF is given
    camera_psf_sigma_px: float = 0.0
    """σ (camera pixels) of the camera lens's Gaussian point spread, integrated over the
    pixels, to compensate (``reliefscan calibrate-camera`` measures it from a slanted edge);
    0 = none: the frames are used as captured."""
    camera_psf_source: str = ""
    """Where ``camera_psf_sigma_px`` came from (a camera calibration file, declared); recorded
    in result.json."""
    photometric_deconvolution: str = "tv"
    """With a camera PSF, how the photometric images (per azimuth, fringe means averaged in)
    are restored before photometric stereo: ``tv`` (joint total-variation deconvolution of
    the K images, edges kept), ``wiener`` (linear, ``photometric_wiener_regularization``) or
    ``off``."""
    tv_weight: float = 0.4
    """Weight μ of the TV deconvolution in units of the photometric images' noise σ (estimated
    from the images themselves)."""
    tv_iterations: int = 300
    """Primal-dual iterations of the TV deconvolution."""
    photometric_wiener_regularization: float = 0.01
    """λ of the linear restoration of the photometric images (``wiener``): smaller restores
    more and amplifies noise more."""
    fringe_deconvolution: str = "wiener"
    """With a camera PSF: ``wiener`` (default) also restores every fringe frame (object,
    reference plane, calibration plate) linearly before its phase is estimated, so that the
    phase at creases and silhouettes is not the blur's mix of its neighbours' (realistic
    tablet: structured-light RMS 34.4 → 7.7 µm, holes 3.4 → 0.2 %); ``off`` leaves them as
    captured."""
    fringe_wiener_regularization: float = 0.003
    """λ of the fringe frames' restoration (see ``kernels.deconvolution.wiener_filter``)."""
    fringe_restoration_select_k: float = 1.5
    """With restored fringe frames, the structured-light height is also computed from the
    frames as captured, and kept where the two agree within this many combined uncertainties
    (the blur does not move a locally linear phase; the restoration only adds noise there);
    0 = the restored height everywhere (one structured-light pass).  1.5 was the best of
    0 / 1 / 1.5 / 2 / 3 / 5 on two realistic tablet scans (full field: SL RMS 7.74 → 7.49 µm,
    beyond 4.5 px of the rim 3.63 → 3.02 µm)."""
    camera_psf_from_scan: bool = True
    """When no camera PSF is given (σ 0, no source), measure it on the calibration object's
    printed slanted edges if the manifest names them (``calibration_object.edge_regions_px``;
    :mod:`.scan_psf`) and compensate it."""
    camera_psf_min_px: float = 0.3
    """A PSF measured from the scan is compensated only when its σ is at least this (and
    three times its uncertainty): a sharper camera's frames are used as captured."""


class Corrector:
    """Applies the corrections of one scan; caches the dark frame and flat-fields.

    Frames are read one group at a time (never the whole scan in memory); groups
    announced with :meth:`prefetch` are read ahead on worker threads.  Use it as a
    context manager, or call :meth:`close`, to stop the workers.
    """

    def __init__(
        self,
        scan: Scan,
        config: CorrectionConfig = CorrectionConfig(),
        saved_flats: Callable[[str, float], np.ndarray | None] | None = None,
    ):
        self.scan = scan
        self.config = config
        from .optics import FrameRestorer

        # the camera PSF's linear restoration of fringe frames (None: off)
        self.restorer = FrameRestorer.from_config(config)
        # saved_flats(role, azimuth): the rig's stored flat-field (None: from the scan's frames)
        self.saved_flats = saved_flats
        self.cos_theta = float(np.cos(np.radians(scan.geometry.polar_angle_deg)))
        fs = scan.camera.full_scale
        # the smallest raw count whose normalized value reaches the saturation level (the
        # test on integers is exact and cheaper than on the float frame)
        levels = np.arange(fs + 1, dtype=np.float32) / np.float32(fs)
        above = np.nonzero(levels >= config.saturation)[0]
        self._saturated_count = int(above[0]) if above.size else fs + 1
        workers = config.read_workers or min(4, os.cpu_count() or 1)
        self._pool = (
            ThreadPoolExecutor(max_workers=workers, thread_name_prefix="frames")
            if workers > 1
            else None
        )
        self._lock = threading.Lock()
        self._flat: dict[tuple[str, float], np.ndarray] = {}
        # announced frames still to be corrected with each flat: at zero it is dropped (a
        # 5 Mpx scan with colour has 48 flat-fields, ~1 GB); unannounced use keeps it cached
        self._flat_uses: dict[tuple[str, float], int] = {}
        self._plan: deque[Group] = deque()
        self._ahead: dict[tuple, Future] = {}
        self._ahead_order: deque[tuple] = deque()
        # linearize(count / full scale) of every count (no saturation): linear() in one gather
        self._linear_table = count_table(fs, scan.camera.response.linearize, fs + 1)
        darks = scan.select("dark")
        H, W = scan.geometry.height, scan.geometry.width
        if darks:
            acc = np.zeros((H, W), np.float64)
            lin = self._pool.map(self.linear, darks) if self._pool else map(self.linear, darks)
            for d in lin:  # summed in manifest order, whichever thread decoded it
                acc += d
            self.dark = (acc / len(darks)).astype(np.float32)
        else:
            self.dark = np.zeros((H, W), np.float32)
        self.n_dark = len(darks)
        # one float32 per count: linearize(count / full scale), NaN from the saturation level
        self._table = count_table(fs, scan.camera.response.linearize, self._saturated_count)
        self._kernel = CorrectFrame(self._table, self.dark)
        self.timeline = ReadTimeline()

    def use_camera_psf(self, config: CorrectionConfig) -> None:
        """Switch to ``config`` (the same one with a camera PSF measured from the scan), before
        any frame group is announced: the fringe frames are restored from now on."""
        from .optics import FrameRestorer

        self.config = config
        self.restorer = FrameRestorer.from_config(config)

    def __enter__(self) -> "Corrector":
        return self

    def __exit__(self, *exc) -> bool:
        self.close()
        return False

    def close(self) -> None:
        """Drop what was read ahead and stop the worker threads."""
        self._plan.clear()
        self._flat_uses.clear()
        for fut in self._ahead.values():
            fut.cancel()
        self._ahead.clear()
        self._ahead_order.clear()
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def linear(self, frame: Frame) -> np.ndarray:
        """Raw frame → linear float32 in [0, 1] through the recorded response (a table of
        one value per count: the same float32 values as ``linearize(raw / full_scale)``)."""
        return np.take(self._linear_table, self.scan.read(frame))

    def flat(self, role: str, azimuth_deg: float) -> np.ndarray:
        """ρ_bg cos θ / smooth(B − D) for a background role at an azimuth (cached)."""
        key = (role, float(azimuth_deg))
        got = self._flat.get(key)
        if got is not None:
            return got
        with self._lock:  # worker threads may ask for the same flat at once
            if key not in self._flat:
                self._flat[key] = self._make_flat(role, azimuth_deg)
            return self._flat[key]

    def _make_flat(self, role: str, azimuth_deg: float) -> np.ndarray:
        if self.saved_flats is not None:
            saved = self.saved_flats(role, azimuth_deg)
            if saved is not None:
                return saved
        frames = self.scan.select(role, azimuth_deg=azimuth_deg)
        if not frames:
            raise KeyError(f"no {role} frame at azimuth {azimuth_deg}")
        b = self.linear(frames[0]) - self.dark
        s = self.config.flatfield_sigma_px
        if s > 0:
            b = cv2.GaussianBlur(b, (0, 0), sigmaX=s, sigmaY=s, borderType=cv2.BORDER_REFLECT)
        with np.errstate(divide="ignore", invalid="ignore"):
            g = np.where(
                b > self.config.min_background,
                self.scan.background_reflectance * self.cos_theta / b,
                np.nan,
            )
        return g.astype(np.float32)

    def corrected(self, frame: Frame, background_role: str = "background_white") -> np.ndarray:
        """Dark-subtracted, linearized, flat-fielded frame; NaN where saturated or unlit background."""
        return self.corrected_stack((frame,), background_role)[0]

    def corrected_stack(
        self,
        frames: Sequence[Frame],
        background_role: str = "background_white",
        *,
        restore: bool = True,
    ) -> np.ndarray:
        """:meth:`corrected` of several frames as one (K, H, W) float32 stack.

        Taken from the read-ahead when this group was announced with :meth:`prefetch` (read
        and corrected on a worker thread), else read now and corrected by the Taichi kernel.
        Fringe frames are restored by the camera PSF when the config asks
        (``fringe_deconvolution``; on this thread) unless ``restore`` is False.
        """
        key = (tuple(f.index for f in frames), background_role)
        fut = self._ahead.pop(key, None)
        if fut is not None:
            self._ahead_order.remove(key)
        self._top_up()
        t = time.perf_counter()
        if fut is not None:  # read and corrected on a worker thread
            stack = fut.result()
            t_got = t_done = time.perf_counter()
        else:  # read now, corrected by the Taichi kernel (both cores)
            raws, flats = self._read_group(tuple(frames), background_role)
            t_got = time.perf_counter()
            g = self.scan.geometry
            stack = np.empty((len(frames), g.height, g.width), np.float32)
            for i, (raw, flat) in enumerate(zip(raws, flats)):
                self._kernel.launch(raw, flat, stack[i])
            del raws  # unmap / free the raw frames now
            t_done = time.perf_counter()
        self.timeline.consumed(t, t_got, t_done, len(frames), fut is not None)
        if restore and self.restorer is not None and self.restorer.applies(frames):
            stack = self.restorer.restore(stack)
        return stack

    def corrected_reference(
        self, frame: Frame, background_role: str = "background_white"
    ) -> np.ndarray:
        """:meth:`corrected` computed per pixel in numpy, as before issue 20 (no table, no
        kernel): the reference the kernel path is tested against."""
        raw = self.scan.read(frame)
        flat = self.flat(background_role, frame.azimuth_deg)
        response = self.scan.camera.response
        out = np.empty(raw.shape, np.float32)
        np.divide(raw, np.float32(self.scan.camera.full_scale), out=out, dtype=np.float32)
        if response.kind != "linear":
            out[...] = response.linearize(out)
        np.subtract(out, self.dark, out=out)
        np.multiply(out, flat, out=out)
        out[raw >= self._saturated_count] = np.nan
        return out

    def prefetch(self, groups: Iterable[Group]) -> None:
        """Announce groups of frames that will be read, in order, with :meth:`corrected_stack`
        (one frame: :meth:`corrected`).  A group read out of order is read then; the
        read-ahead of the others stays queued."""
        groups = [(tuple(f), role) for f, role in groups]
        with self._lock:
            for frames, role in groups:
                for f in frames:
                    key = (role, float(f.azimuth_deg))
                    self._flat_uses[key] = self._flat_uses.get(key, 0) + 1
        self._plan.extend(groups)
        self._top_up()

    def _top_up(self) -> None:
        if self._pool is None:
            self._plan.clear()
            return
        while self._plan and len(self._ahead) < self.config.prefetch_depth:
            frames, role = self._plan.popleft()
            key = (tuple(f.index for f in frames), role)
            if key in self._ahead:
                continue
            self._ahead[key] = self._pool.submit(self._read_corrected, frames, role)
            self._ahead_order.append(key)

    def _read_group(
        self, frames: tuple[Frame, ...], background_role: str
    ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """The raw frames (decoded, or mapped with their pages faulted in) and their
        flat-fields; on a worker thread when announced."""
        t = time.perf_counter()
        raws, flats = [], []
        for f in frames:
            raw = self.scan.read(f)
            if not raw.flags.owndata:  # a map: read its pages here, not in the kernel
                np.bitwise_or.reduce(raw.reshape(-1)[::2048])
            raws.append(raw)
            flats.append(self.flat(background_role, f.azimuth_deg))
            self._flat_used((background_role, float(f.azimuth_deg)))
        self.timeline.read(t, time.perf_counter(), len(frames))
        return raws, flats

    def _read_corrected(self, frames: tuple[Frame, ...], background_role: str) -> np.ndarray:
        """A group read ahead, corrected on this worker thread
        (:meth:`CorrectFrame.apply_on_host`: the kernel's values, in numpy, which releases the
        GIL, so the correction overlaps the stages' kernels and Python on the other threads;
        the kernel on the stage's thread would take both cores away from them — 5 Mpx: ~8 ms
        a frame there, ~17 ms here on one core)."""
        raws, flats = self._read_group(frames, background_role)
        t = time.perf_counter()
        g = self.scan.geometry
        stack = np.empty((len(frames), g.height, g.width), np.float32)
        for i, (raw, flat) in enumerate(zip(raws, flats)):
            self._kernel.apply_on_host(raw, flat, stack[i])
        del raws
        self.timeline.corrected(time.perf_counter() - t)
        return stack

    def _flat_used(self, key: tuple[str, float]) -> None:
        with self._lock:
            n = self._flat_uses.get(key)
            if n is None:
                return
            if n > 1:
                self._flat_uses[key] = n - 1
            else:  # its last announced frame: a later unannounced use recomputes it
                del self._flat_uses[key]
                self._flat.pop(key, None)


class ReadTimeline:
    """When frames were read (worker threads or the caller) and how long the stages waited
    for them; the pipeline puts :meth:`to_json` in result.json (``timeline.reading``)."""

    def __init__(self):
        self._lock = threading.Lock()
        self.origin = time.perf_counter()
        self.reads: list[tuple[float, float, int, str]] = []
        self.waits: list[tuple[float, float, int, bool]] = []
        self.correct_s = 0.0

    def read(self, t0: float, t1: float, n: int) -> None:
        with self._lock:
            self.reads.append((t0, t1, n, threading.current_thread().name))

    def corrected(self, seconds: float) -> None:
        """Time a worker thread spent correcting a group it read ahead."""
        with self._lock:
            self.correct_s += seconds

    def consumed(self, t0: float, t_got: float, t1: float, n: int, ahead: bool) -> None:
        with self._lock:
            self.waits.append((t0, t_got, n, ahead))
            self.correct_s += t1 - t_got

    def to_json(self, origin: float | None = None) -> dict:
        """Seconds from ``origin`` (perf_counter; default this timeline's creation)."""
        o = self.origin if origin is None else origin
        with self._lock:
            reads, waits = list(self.reads), list(self.waits)
        return {
            "frames_read": sum(r[2] for r in reads),
            "read_busy_s": sum(r[1] - r[0] for r in reads),
            "wait_s": sum(w[1] - w[0] for w in waits),
            "correct_s": self.correct_s,
            "groups_read_ahead": sum(1 for w in waits if w[3]),
            "groups_read_on_demand": sum(1 for w in waits if not w[3]),
            # [start, end, frames, thread] of each group read; [start, end] of each wait
            "reads": [[round(r[0] - o, 4), round(r[1] - o, 4), r[2], r[3]] for r in reads],
            "waits": [
                [round(w[0] - o, 4), round(w[1] - o, 4)] for w in waits if w[1] - w[0] > 1e-3
            ],
        }


def release_freed_memory() -> None:
    """Hand freed heap memory back to the system (glibc ``malloc_trim``; elsewhere nothing).

    Stages free many 5 Mpx temporaries, several on worker threads whose malloc arenas
    otherwise keep them resident; trimming at stage boundaries keeps the peak RSS that
    of the live arrays."""
    global _malloc_trim
    if _malloc_trim is None:
        _malloc_trim = False
        try:
            import ctypes

            _malloc_trim = ctypes.CDLL("libc.so.6").malloc_trim
        except (OSError, AttributeError):
            pass
    if _malloc_trim:
        _malloc_trim(0)


_malloc_trim = None
