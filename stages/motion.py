"""Camera paths and their conventions (SPEC §1, compatible with the authors' release).

A path here is ``(centers, quats)``: camera centres in the world, (N, 3), and
camera-to-world rotations as (w, x, y, z) quaternions, (N, 4), one per 15-fps frame.
COLMAP stores world-to-camera ``(R, t)``; the camera centre is ``C = −Rᵀ t`` and the
camera-to-world rotation ``Rᵀ``.

- Relative to the first frame: ``t_i' = R0ᵀ (C_i − C_0)``, ``q_i' = q0⁻¹ ⊗ q_i``.
- Motion, one frame per step: ``v_t = C_{t+1} − C_t``, ``ω_t = log(q_{t+1} ⊗ q_t⁻¹)``;
  stored in the local frame of the current pose: ``R_tᵀ v``, ``R_tᵀ ω``.
- Horizontal flip: ``x → −x``; ``q (w,x,y,z) → (w,x,−y,−z)``; ``v_x → −v_x``;
  ``ω → (ωx, −ωy, −ωz)``; the image flipped left-right.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.geometry import qvec_to_rotmat
from stages.ukf import normalise, qconj, qexp, qlog, qmul, sign_continuous


def rotmats(quats: np.ndarray) -> np.ndarray:
    """(N, 4) quaternions → (N, 3, 3) rotation matrices."""
    w, x, y, z = normalise(np.asarray(quats, float)).T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], 1)


def relative_to_first(centers: np.ndarray, quats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    centers, quats = np.asarray(centers, float), normalise(np.asarray(quats, float))
    R0 = qvec_to_rotmat(quats[0])
    positions = (centers - centers[0]) @ R0  # rows of R0ᵀ (C_i − C_0)
    return positions, sign_continuous(qmul(qconj(quats[0]), quats))


def motions(positions: np.ndarray, quats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Local-frame (v, ω) for steps 0..N-2 of a path."""
    positions, quats = np.asarray(positions, float), normalise(np.asarray(quats, float))
    v = np.diff(positions, axis=0)
    w = qlog(qmul(quats[1:], qconj(quats[:-1])))
    R = rotmats(quats[:-1])
    return np.einsum("nji,nj->ni", R, v), np.einsum("nji,nj->ni", R, w)


def integrate(position0, quat0, v_local: np.ndarray, w_local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The path that local motions drive from a start pose (inverse of ``motions``)."""
    p = [np.asarray(position0, float)]
    q = [normalise(np.asarray(quat0, float))]
    for v, w in zip(np.asarray(v_local, float), np.asarray(w_local, float)):
        R = qvec_to_rotmat(q[-1])
        p.append(p[-1] + R @ v)
        q.append(normalise(qmul(qexp(R @ w), q[-1])))
    return np.array(p), sign_continuous(np.array(q))


FLIP_POSITION = np.array([-1.0, 1.0, 1.0])
FLIP_QUAT = np.array([1.0, 1.0, -1.0, -1.0])
FLIP_OMEGA = np.array([1.0, -1.0, -1.0])


def flip_horizontal(positions, quats, v_local=None, w_local=None):
    """The SPEC's augmentation, on poses relative to the first frame (and motions)."""
    out = [np.asarray(positions) * FLIP_POSITION, np.asarray(quats) * FLIP_QUAT]
    if v_local is not None:
        out += [np.asarray(v_local) * FLIP_POSITION, np.asarray(w_local) * FLIP_OMEGA]
    return tuple(out)


def speeds(centers: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.diff(np.asarray(centers, float), axis=0), axis=1)


# -- reading paths ---------------------------------------------------------------------
def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """TUM text (``t x y z qx qy qz qw``, camera-to-world; extra columns ignored)."""
    rows = []
    for number, line in enumerate(Path(path).read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        try:
            rows.append([float(v) for v in parts[:8]])
        except ValueError:
            raise ValueError(f"{path}:{number}: not a TUM line (t x y z qx qy qz qw): {line[:60]!r}") from None
        if len(rows[-1]) < 8:
            raise ValueError(f"{path}:{number}: expected 8 columns, got {len(parts)}")
    if not rows:
        raise ValueError(f"{path}: no poses")
    a = np.array(rows)
    order = np.argsort(a[:, 0], kind="stable")
    a = a[order]
    return a[:, 0], a[:, 1:4], a[:, [7, 4, 5, 6]]


def read_colmap_model(folder: str | Path, fps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A COLMAP model folder: registered images in name order, one frame each at ``fps``
    (a name's trailing number is its frame index when every name has one)."""
    import re

    import pycolmap

    rec = pycolmap.Reconstruction(str(folder))
    images = sorted(rec.images.values(), key=lambda im: im.name)
    if not images:
        raise ValueError(f"{folder}: no registered images")
    numbers = [re.findall(r"\d+", Path(im.name).stem) for im in images]
    if all(numbers):
        index = np.array([int(n[-1]) for n in numbers], float)
    else:
        index = np.arange(len(images), dtype=float)
    centers, quats = [], []
    for im in images:
        pose = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
        R = np.asarray(pose.rotation.matrix())
        t = np.asarray(pose.translation)
        centers.append(-R.T @ t)
        x, y, z, w = np.asarray(pose.rotation.quat)  # pycolmap: (x, y, z, w), world→camera
        quats.append(qconj(np.array([w, x, y, z])))
    order = np.argsort(index, kind="stable")
    return (index[order] - index[order][0]) / fps, np.array(centers)[order], np.array(quats)[order]


def resample(times: np.ndarray, centers: np.ndarray, quats: np.ndarray, fps: float = 15.0,
             max_gap_s: float = 0.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The path at ``fps`` from its first to last sample (linear centres, slerp rotations).
    Stretches longer than ``max_gap_s`` without a sample are cut: the longest run is kept."""
    from scipy.spatial.transform import Rotation, Slerp

    times = np.asarray(times, float)
    if len(times) < 2:
        raise ValueError("a path needs at least two poses")
    breaks = np.flatnonzero(np.diff(times) > max_gap_s)
    bounds = np.r_[0, breaks + 1, len(times)]
    a, b = max(zip(bounds[:-1], bounds[1:]), key=lambda ab: times[ab[1] - 1] - times[ab[0]])
    times, centers, quats = times[a:b], np.asarray(centers)[a:b], np.asarray(quats)[a:b]
    ticks = times[0] + np.arange(int(np.floor((times[-1] - times[0]) * fps + 1e-9)) + 1) / fps
    ticks = np.minimum(ticks, times[-1])  # k/fps may overshoot the last time by an ulp
    c = np.stack([np.interp(ticks, times, centers[:, k]) for k in range(3)], 1)
    xyzw = Slerp(times, Rotation.from_quat(normalise(quats)[:, [1, 2, 3, 0]]))(ticks).as_quat()
    return ticks, c, sign_continuous(xyzw[:, [3, 0, 1, 2]])
