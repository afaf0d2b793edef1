"""Phase estimators judged on real frames: the flat board of ``data/fringes-real`` (issue 13).

The board (``plane/17_F_J.png``, README beside the data) was captured with 12 steps of 30
degrees at four frequencies F = 1..4 (F = 4 finest, period ~22.4 px; F = 3 ~89.6 px) by an
8-bit camera under a projector that was not linearized (second harmonic B2/B1 ~ 0.2).  Any
N of the 12 frames spaced 12 / N apart form an N-step set of 360 / N degrees (N = 3, 4, 6,
12); the 12-step least-squares phase is the reference.  An estimator's error on a set is the
wrapped difference to the reference (less the set's known step offset), after removing a
degree-2 surface fitted over ``mask_17.png`` (which takes any constant and smooth difference
away), as an RMS over the mask.  The 12-step phase's own error is estimated from the two
disjoint 6-step sets (odd and even J): half their difference, the same surface removed.

``python -m scripts.bench --phase-real`` (``reliefscan bench --phase-real``) prints the table
that the README quotes; ``tests/test_phase_real.py`` holds its done-when figures.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ReliefscanError
from ..scan.imageio import read_image

STEPS = 12
STEP_DEG = 30.0
FREQUENCIES = (4, 3)
"""The two finest frequencies (issue 13's done-when)."""
SURFACE_DEGREE = 2


def default_data_dir() -> Path:
    """``$RELIEFSCAN_DATA/fringes-real``, else ``shared/data/fringes-real`` beside the checkout
    (the tests' DiLiGenT convention)."""
    env = os.environ.get("RELIEFSCAN_DATA")
    base = Path(env) if env else Path(__file__).resolve().parents[3] / "shared" / "data"
    return base / "fringes-real"


@dataclass(frozen=True)
class Board:
    """The board's frames of the chosen frequencies and its mask."""

    frames: dict
    """F -> (12, H, W) float32 frames J = 1..12 (index J - 1)."""
    mask: np.ndarray
    """(H, W) bool, True where valid."""
    folder: Path


def load_board(folder: str | os.PathLike | None = None, frequencies=FREQUENCIES) -> Board:
    """Read ``plane/17_F_J.png`` (J = 1..12) for each F and ``plane/mask_17.png``.

    Raises
    ------
    ReliefscanError
        A missing or unreadable file, or frames of different sizes (named in the message).
    """
    folder = Path(folder) if folder is not None else default_data_dir()
    plane = folder / "plane"
    if not plane.is_dir():
        raise ReliefscanError(
            f"{plane}: no such folder (the real fringe captures; set "
            "RELIEFSCAN_DATA or pass the folder)"
        )
    mask_file = plane / "mask_17.png"
    try:
        mask = read_image(mask_file)
    except (OSError, ValueError) as exc:
        raise ReliefscanError(f"{mask_file}: {exc}") from None
    if mask.ndim != 2:
        raise ReliefscanError(f"{mask_file}: expected a grayscale mask, got shape {mask.shape}")
    frames = {}
    for f in frequencies:
        stack = np.empty((STEPS,) + mask.shape, np.float32)
        for j in range(1, STEPS + 1):
            path = plane / f"17_{f}_{j}.png"
            try:
                img = read_image(path)
            except (OSError, ValueError) as exc:
                raise ReliefscanError(f"{path}: {exc}") from None
            if img.shape != mask.shape:
                raise ReliefscanError(
                    f"{path}: shape {img.shape}, expected {mask.shape} (the mask's)"
                )
            stack[j - 1] = img
        frames[int(f)] = stack
    return Board(frames=frames, mask=mask > 0, folder=folder)


def surface_residual(
    error: np.ndarray, mask: np.ndarray, degree: int = SURFACE_DEGREE
) -> tuple[np.ndarray, float]:
    """``error`` less its least-squares polynomial surface of ``degree`` over ``mask`` (and
    finite pixels); returns (residual map, RMS over those pixels)."""
    h, w = error.shape
    yy, xx = np.mgrid[0:h, 0:w]
    xn = (xx - 0.5 * w) / w
    yn = (yy - 0.5 * h) / h
    use = mask & np.isfinite(error)
    cols = [xn**i * yn**j for i in range(degree + 1) for j in range(degree + 1 - i)]
    design = np.stack([c[use] for c in cols], axis=1)
    coef, *_ = np.linalg.lstsq(design, error[use].astype(np.float64), rcond=None)
    fit = sum(c * k for c, k in zip(cols, coef))
    res = error - fit
    return res, float(np.sqrt(np.mean(res[use] ** 2)))


def _wrap(x):
    return np.angle(np.exp(1j * np.asarray(x, dtype=np.float64)))


def phase_error_rms(phase, reference, offset_rad, mask) -> float:
    """RMS of wrap(phase - reference - offset) after the degree-2 surface, over ``mask``."""
    return surface_residual(_wrap(phase - reference - offset_rad), mask)[1]


def frame_sets(n: int) -> list[list[int]]:
    """The disjoint N-step sets of the 12 frames, as 0-based frame indices (J - 1)."""
    if STEPS % n:
        raise ValueError(f"N = {n} does not divide {STEPS}")
    return [list(range(s, STEPS, STEPS // n)) for s in range(STEPS // n)]


def evaluate_board(board: Board) -> dict:
    """Every estimator on every frame set of every frequency of ``board``.

    Returns ``{"rows": [...], "reference": {F: ...}}``; a row has ``frequency``, ``estimator``
    (a label), ``n_steps``, ``frames_J`` (1-based, as the file names), ``rms_rad`` and, where
    the estimator measures one, ``step_deg``.
    """
    from kernels.structured_light import (
        compensable,
        compensate_phase,
        estimate_phase,
        estimate_phase_error,
        estimate_phase_steps,
        ripple_orders,
    )

    rows = []
    reference = {}
    mask = board.mask
    for f, stack in board.frames.items():
        ref = estimate_phase(stack, estimator="lsq").phase.astype(np.float64)
        odd = estimate_phase(stack[0::2], estimator="lsq").phase
        even = estimate_phase(stack[1::2], estimator="lsq").phase
        half = 0.5 * _wrap(even - odd - math.radians(STEP_DEG))
        split = surface_residual(half, mask)[1]
        reference[f] = {
            "split_half_rms_rad": split,
            "note": "half the difference of the odd-J and even-J 6-step phases",
        }
        rows.append(
            {
                "frequency": f,
                "estimator": "lsq",
                "n_steps": 12,
                "frames_J": list(range(1, 13)),
                "rms_rad": split,
                "how": "split-half estimate of its own error",
            }
        )
        for n in (6, 4, 3):
            for idx in frame_sets(n):
                sub = stack[idx]
                offset = math.radians(STEP_DEG * idx[0])
                js = [i + 1 for i in idx]

                # add() binds this iteration's values (it is called within the iteration only)
                def add(label, phase, *, f=f, n=n, js=js, ref=ref, offset=offset, **extra):
                    rows.append(
                        {
                            "frequency": f,
                            "estimator": label,
                            "n_steps": n,
                            "frames_J": js,
                            "rms_rad": phase_error_rms(phase, ref, offset, mask),
                            **extra,
                        }
                    )

                lsq = estimate_phase(sub, estimator="lsq").phase
                add("lsq", lsq)
                valid = mask
                curve = estimate_phase_error(lsq, valid, harmonics=ripple_orders("lsq", n))
                ok, why = compensable(curve)
                add(
                    "lsq + compensation",
                    compensate_phase(lsq, curve if ok else None),
                    ripple_rms_rad=None if curve is None else curve.rms,
                    compensated=ok,
                    reason=why,
                )
                steps = estimate_phase_steps(sub, nominal_step_rad=math.radians(360.0 / n))
                add(
                    "lsq, measured steps",
                    estimate_phase(sub, estimator="lsq", steps_rad=steps.steps_rad).phase,
                    step_deg=math.degrees(steps.step_rad),
                    max_step_deviation_deg=math.degrees(steps.max_deviation_rad),
                )
                if n == 4:
                    add("four_step", estimate_phase(sub, estimator="four_step").phase)
                    carre = estimate_phase(sub, estimator="carre")
                    add("carre", carre.phase, step_deg=math.degrees(carre.step_rad))
                    ccurve = estimate_phase_error(
                        carre.phase, valid, harmonics=ripple_orders("carre", 4)
                    )
                    ok, why = compensable(ccurve)
                    add(
                        "carre + compensation",
                        compensate_phase(carre.phase, ccurve if ok else None),
                        compensated=ok,
                        reason=why,
                        curve_min_slope=None if ccurve is None else ccurve.min_slope(),
                    )
    return {
        "rows": rows,
        "reference": reference,
        "folder": str(board.folder),
        "surface_degree": SURFACE_DEGREE,
    }


def summary_table(result: dict) -> list[dict]:
    """Rows (estimator, N) x frequency: the worst and the mean RMS over the frame sets."""
    out = {}
    for r in result["rows"]:
        key = (r["estimator"], r["n_steps"])
        e = out.setdefault(key, {"estimator": r["estimator"], "n_steps": r["n_steps"]})
        vals = e.setdefault(r["frequency"], [])
        vals.append(r["rms_rad"])
    table = []
    for e in out.values():
        row = {"estimator": e["estimator"], "n_steps": e["n_steps"]}
        for f in sorted(k for k in e if isinstance(k, int)):
            row[f] = {"max": max(e[f]), "mean": float(np.mean(e[f])), "sets": len(e[f])}
        table.append(row)
    return table
