"""Declared poses of an object on the stage (issue 21), in the object frame of a tablet.

The object frame has the obverse toward +z, the right edge toward +x, the top edge toward +y
(mm).  A *named pose* is the face toward the camera: ``obverse`` (as it lies), ``reverse``
(flipped about the long axis), ``right-edge`` / ``left-edge`` (standing on the opposite
edge), ``top-edge`` / ``bottom-edge``; the face's in-plane axis ``e_u`` runs along the image's
x.  A pose maps object to scan coordinates: ``p_scan = R p_object + t``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FACES: dict[str, tuple[tuple[int, ...], tuple[int, ...], tuple[int, ...]]] = {
    # name: (e_f, e_u, e_v) with e_u x e_v = e_f
    "obverse": ((0, 0, 1), (1, 0, 0), (0, 1, 0)),
    "reverse": ((0, 0, -1), (1, 0, 0), (0, -1, 0)),
    "right-edge": ((1, 0, 0), (0, 1, 0), (0, 0, 1)),
    "left-edge": ((-1, 0, 0), (0, -1, 0), (0, 0, 1)),
    "top-edge": ((0, 1, 0), (-1, 0, 0), (0, 0, 1)),
    "bottom-edge": ((0, -1, 0), (1, 0, 0), (0, 0, 1)),
}
"""The six faces and their axes in the object frame.  A named pose ``NAME`` lays the solid
on the stage with face ``NAME`` toward the camera and ``e_u`` along the image's x."""

POSES = tuple(FACES)


def face_axes(name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(e_f, e_u, e_v) of a face as float arrays."""
    if name not in FACES:
        raise ValueError(f"unknown face {name!r}; expected one of {', '.join(FACES)}")
    return tuple(np.asarray(v, dtype=np.float64) for v in FACES[name])


def rotation_xyz(deg: tuple[float, float, float]) -> np.ndarray:
    """Rotation about x, then y, then z (degrees, fixed axes)."""
    ax, ay, az = np.radians(np.asarray(deg, dtype=np.float64))
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def named_rotation(name: str) -> np.ndarray:
    """Rotation object → scan of the named pose: face ``name`` up, its ``e_u`` along +x."""
    ef, eu, ev = face_axes(name)
    return np.stack([eu, ev, ef])  # rows: R e_u = x, R e_v = y, R e_f = z


@dataclass(frozen=True)
class Pose:
    """A rigid placement of the solid on the stage: ``p_scan = rotation @ p_object + translation``."""

    rotation: np.ndarray
    translation: np.ndarray
    name: str = ""

    def apply(self, p: np.ndarray) -> np.ndarray:
        return np.asarray(p, dtype=np.float64) @ self.rotation.T + self.translation

    def matrix(self) -> np.ndarray:
        """4 x 4 homogeneous matrix."""
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation
        return m

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "rotation": self.rotation.tolist(),
            "translation_mm": self.translation.tolist(),
            "convention": "p_scan = rotation @ p_object + translation_mm (mm)",
        }

    @staticmethod
    def from_dict(d: dict) -> "Pose":
        return Pose(
            np.asarray(d["rotation"], dtype=np.float64),
            np.asarray(d["translation_mm"], dtype=np.float64),
            str(d.get("name", "")),
        )


def invert(m: np.ndarray) -> np.ndarray:
    """Inverse of a 4 x 4 rigid transform."""
    out = np.eye(4)
    out[:3, :3] = m[:3, :3].T
    out[:3, 3] = -m[:3, :3].T @ m[:3, 3]
    return out


def from_declared(rotation: np.ndarray, center_mm: np.ndarray) -> np.ndarray:
    """Scan → object transform (4 x 4) of a face declared in a pose of rotation ``R``
    (object → scan) whose object centre the scan puts at ``center_mm``:
    ``p_object = Rᵀ (p_scan − c)``."""
    m = np.eye(4)
    m[:3, :3] = np.asarray(rotation, dtype=np.float64).T
    m[:3, 3] = -m[:3, :3] @ np.asarray(center_mm, dtype=np.float64)
    return m


def perturbed(m: np.ndarray, deg: float, mm: float, rng: np.random.Generator) -> np.ndarray:
    """``m`` followed by a rotation of exactly ``deg`` about a random axis through the object
    centre (the model origin) and a shift of exactly ``mm`` in a random direction."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    a = np.radians(deg)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    r = np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * (k @ k)
    d = rng.normal(size=3)
    d *= mm / np.linalg.norm(d)
    p = np.eye(4)
    p[:3, :3] = r
    p[:3, 3] = d
    return p @ m


def rotation_angle_deg(r: np.ndarray) -> float:
    """Angle of a rotation matrix, degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(r[:3, :3]) - 1) / 2, -1.0, 1.0))))


def pose_errors(
    estimated: list[np.ndarray], truth: list[np.ndarray], points: list[np.ndarray]
) -> list[dict]:
    """Errors of estimated scan → model transforms against true scan → object ones, in the
    gauge of face 0 (the model is put on the truth by face 0's pair: the merge fixes face 0,
    so face 0's own error is the declared one and the others' are relative to it).

    Each entry: the rotation error (degrees), and the RMS and largest displacement (µm) of
    that face's own points between where the estimate and the truth put them."""
    gauge = truth[0] @ invert(estimated[0])
    out = []
    for k, (e, t, p) in enumerate(zip(estimated, truth, points)):
        d = gauge @ e @ invert(t)  # truth-object → estimated-object, ideally identity
        q = p @ t[:3, :3].T + t[:3, 3]
        moved = q @ d[:3, :3].T + d[:3, 3]
        disp = np.linalg.norm(moved - q, axis=1) * 1000.0
        out.append(
            {
                "face": k,
                "rotation_deg": rotation_angle_deg(d),
                "rms_um": float(np.sqrt(np.mean(disp**2))),
                "max_um": float(disp.max()),
            }
        )
    return out


def measured_rotation(
    points: np.ndarray, normals: np.ndarray, declared: np.ndarray, max_correction_deg: float = 25.0
) -> tuple[np.ndarray, float]:
    """The declared rotation (object → scan) corrected by what the face shows of its axes.

    For a tablet lying on a face (or standing on an edge) the face toward the camera is
    flat enough that the densest direction of its normals is its axis ``e_f``, and its
    outline's long axis is ``e_u`` (the longer in-face axis, which every named pose puts
    along the image's x).  The measured frame replaces the declared one when they differ by
    less than ``max_correction_deg`` (a face lying a few degrees askew on the stage, turned
    on it); otherwise the declaration stands.  Returns (rotation, correction in degrees)."""
    rd = np.asarray(declared, dtype=np.float64)
    xy = points[:, :2]
    nz = normals[:, 2]
    front = nz > np.cos(np.radians(40.0))
    if front.sum() < 20:
        return rd, 0.0
    # the densest direction of the normals (mean shift, weights 1/n_z: the surface area of a
    # pixel): the flat part of the face toward the camera
    w = 1.0 / np.maximum(nz[front], 0.1)
    nf = normals[front]
    f = (nf * w[:, None]).sum(0)
    f /= np.linalg.norm(f)
    for _ in range(10):
        near = nf @ f > np.cos(np.radians(12.0))
        if near.sum() < 10:
            break
        f_new = (nf[near] * w[near, None]).sum(0)
        f_new /= np.linalg.norm(f_new)
        if f_new @ f > np.cos(np.radians(1e-3)):
            f = f_new
            break
        f = f_new
    cov = np.cov((xy - xy.mean(0)).T)
    evals, evecs = np.linalg.eigh(cov)
    major = np.array([evecs[0, 1], evecs[1, 1], 0.0])
    ef_obj, eu_obj = rd[2], rd[0]  # object-frame axes the declaration puts along z and x
    eu_scan = rd @ eu_obj  # = +x for a named pose, turned by any declared tilt
    if major @ eu_scan < 0:
        major = -major
    u = major - (major @ f) * f
    u /= np.linalg.norm(u)
    v = np.cross(f, u)
    ev_obj = np.cross(ef_obj, eu_obj)
    meas = np.stack([u, v, f], 1) @ np.stack([eu_obj, ev_obj, ef_obj], 0)
    corr = rotation_angle_deg(meas @ rd.T)
    if evals[1] < 1.2 * evals[0] or corr > max_correction_deg:  # a round outline: no long axis
        return rd, 0.0
    return meas, corr
