"""Small self-contained charts (drawn with OpenCV, no plotting library) for reports.

Only what ``reliefscan evaluate`` needs: a histogram with labelled axes, written as an
8-bit RGB PNG that any image viewer (and ImageJ) opens.
"""

from __future__ import annotations

import os

import numpy as np

from ..scan.imageio import write_png

_FONT_SCALE = 0.45
_INK = (30, 30, 30)
_BAR = (70, 110, 180)
_GRID = (225, 225, 225)
_MARK = (200, 60, 40)


def _nice_step(span: float, target_ticks: int) -> float:
    """A 1-2-5 step that divides ``span`` into about ``target_ticks`` intervals."""
    raw = span / max(target_ticks, 1)
    mag = 10.0 ** np.floor(np.log10(raw))
    for m in (1.0, 2.0, 5.0, 10.0):
        if raw <= m * mag:
            return float(m * mag)
    return float(10.0 * mag)


def histogram_image(
    values: np.ndarray,
    *,
    bins: int = 60,
    value_range: tuple[float, float] | None = None,
    title: str = "",
    xlabel: str = "",
    markers: dict[str, float] | None = None,
    size: tuple[int, int] = (480, 720),
) -> np.ndarray:
    """Render a histogram of ``values`` as an (H, W, 3) uint8 RGB image.

    Parameters
    ----------
    values : 1-D array of finite values (non-finite ones are ignored)
    bins : number of equal-width bins over ``value_range``
    value_range : (lo, hi); default (0, 99.5th percentile) for non-negative data, else (min, max)
    title, xlabel : text drawn above the plot and under the x axis
    markers : {label: x} vertical lines (e.g. the mean and the median)
    size : (height, width) in pixels
    """
    import cv2

    v = np.asarray(values, dtype=np.float64).ravel()
    v = v[np.isfinite(v)]
    if v.size == 0:
        raise ValueError("histogram of no finite values")
    if value_range is None:
        lo = 0.0 if v.min() >= 0 else float(v.min())
        hi = float(np.percentile(v, 99.5)) if v.min() >= 0 else float(v.max())
        if hi <= lo:
            hi = lo + 1.0
        value_range = (lo, hi)
    lo, hi = map(float, value_range)
    counts, edges = np.histogram(np.clip(v, lo, hi), bins=bins, range=(lo, hi))
    over = int((v > hi).sum())
    if over:
        title = (
            f"{title}  (last bin: {over} values > {hi:.3g})"
            if title
            else f"last bin: {over} > {hi:.3g}"
        )
    frac = counts / v.size

    H, W = size
    img = np.full((H, W, 3), 255, np.uint8)
    left, right, top, bottom = 70, 20, 40, 55
    pw, ph = W - left - right, H - top - bottom
    ymax = float(frac.max()) * 1.08 or 1.0
    ystep = _nice_step(ymax, 5)
    xstep = _nice_step(hi - lo, 8)

    def px(x):
        return int(round(left + (x - lo) / (hi - lo) * pw))

    def py(y):
        return int(round(top + ph - y / ymax * ph))

    for k in range(1, int(ymax / ystep) + 1):  # horizontal grid + y labels
        y = k * ystep
        cv2.line(img, (left, py(y)), (left + pw, py(y)), _GRID, 1)
        cv2.putText(
            img,
            f"{100 * y:g}%",
            (5, py(y) + 4),
            cv2.FONT_HERSHEY_SIMPLEX,
            _FONT_SCALE,
            _INK,
            1,
            cv2.LINE_AA,
        )
    for i, f in enumerate(frac):
        x0, x1 = px(edges[i]), px(edges[i + 1])
        if f > 0:
            cv2.rectangle(img, (x0, py(f)), (max(x1 - 1, x0), py(0)), _BAR, -1)
    cv2.line(img, (left, top + ph), (left + pw, top + ph), _INK, 1)
    cv2.line(img, (left, top), (left, top + ph), _INK, 1)
    x = np.ceil(lo / xstep) * xstep
    while x <= hi + 1e-9 * (hi - lo):
        cv2.line(img, (px(x), top + ph), (px(x), top + ph + 5), _INK, 1)
        label = f"{x:g}"
        cv2.putText(
            img,
            label,
            (px(x) - 4 * len(label), top + ph + 20),
            cv2.FONT_HERSHEY_SIMPLEX,
            _FONT_SCALE,
            _INK,
            1,
            cv2.LINE_AA,
        )
        x += xstep
    for i, (label, xm) in enumerate((markers or {}).items()):
        if lo <= xm <= hi:
            cv2.line(img, (px(xm), top), (px(xm), top + ph), _MARK, 1)
            cv2.putText(
                img,
                f"{label} {xm:.3g}",
                (px(xm) + 4, top + 14 + 16 * i),
                cv2.FONT_HERSHEY_SIMPLEX,
                _FONT_SCALE,
                _MARK,
                1,
                cv2.LINE_AA,
            )
    if title:
        cv2.putText(img, title, (left, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.55, _INK, 1, cv2.LINE_AA)
    if xlabel:
        cv2.putText(
            img,
            xlabel,
            (left + pw // 2 - 4 * len(xlabel), H - 10),
            cv2.FONT_HERSHEY_SIMPLEX,
            _FONT_SCALE,
            _INK,
            1,
            cv2.LINE_AA,
        )
    return img


def write_histogram_png(path: str | os.PathLike, values: np.ndarray, **kwargs) -> None:
    """:func:`histogram_image` written atomically to ``path`` (PNG)."""
    write_png(path, histogram_image(values, **kwargs))
