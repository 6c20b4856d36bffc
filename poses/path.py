"""Camera paths and the SPEC's conventions (compatible with the authors' release).

A path is ``(centers, quats)``: camera centres in the world, (N, 3), and camera→world
rotations as (w, x, y, z) quaternions, (N, 4), one per frame.

- Relative to the first frame: ``t_i' = R0ᵀ (C_i − C_0)``, ``q_i' = q0⁻¹ ⊗ q_i``.
- Motion, one frame per step: ``v_t = C_{t+1} − C_t``, ``ω_t = log(q_{t+1} ⊗ q_t⁻¹)``,
  stored in the local frame of the current pose: ``R_tᵀ v``, ``R_tᵀ ω``.
- Horizontal flip: ``x → −x``; ``q (w,x,y,z) → (w,x,−y,−z)``; ``v_x → −v_x``;
  ``ω → (ωx, −ωy, −ωz)``; the image flipped left-right.
"""
from __future__ import annotations

import numpy as np

from poses.quaternion import normalise, qconj, qexp, qlog, qmul, sign_continuous, to_matrix


def relative_to(origin_p: np.ndarray, origin_q: np.ndarray, positions: np.ndarray,
                quats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Poses relative to an origin pose: ``R0ᵀ (p − p0)``, ``q0⁻¹ ⊗ q`` (SPEC §1). Batched:
    origin (..., 3) / (..., 4), poses (..., N, 3) / (..., N, 4). ``train.geometry.rereference``
    is its torch twin (tests/test_geometry.py holds them equal)."""
    origin_p, origin_q = np.asarray(origin_p, float), np.asarray(origin_q, float)
    R0 = to_matrix(origin_q)  # (..., 3, 3)
    positions = (np.asarray(positions, float) - origin_p[..., None, :]) @ R0  # rows of R0ᵀ (p − p0)
    return positions, qmul(qconj(origin_q)[..., None, :], np.asarray(quats, float))


def relative_to_first(centers: np.ndarray, quats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    centers, quats = np.asarray(centers, float), normalise(np.asarray(quats, float))
    positions, rel_q = relative_to(centers[0], quats[0], centers, quats)
    return positions, sign_continuous(rel_q)


def motions(positions: np.ndarray, quats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Local-frame (v, ω) for steps 0..N-2 of a path."""
    positions, quats = np.asarray(positions, float), normalise(np.asarray(quats, float))
    v = np.diff(positions, axis=0)
    w = qlog(qmul(quats[1:], qconj(quats[:-1])))
    R = to_matrix(quats[:-1])
    return np.einsum("nji,nj->ni", R, v), np.einsum("nji,nj->ni", R, w)


def integrate(position0, quat0, v_local: np.ndarray, w_local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The path that local motions drive from a start pose (inverse of ``motions``).
    Each step depends on the last, so this is a loop (a policy rollout uses one step)."""
    p = [np.asarray(position0, float)]
    q = [normalise(np.asarray(quat0, float))]
    for v, w in zip(np.asarray(v_local, float), np.asarray(w_local, float)):
        R = to_matrix(q[-1])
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


def longest_run(mask) -> tuple[int, int]:
    """[start, end) of the longest run of True in ``mask`` ((0, 0) when there is none)."""
    mask = np.r_[False, np.asarray(mask, bool), False]
    edges = np.flatnonzero(np.diff(mask.astype(np.int8)))
    if not len(edges):
        return 0, 0
    starts, ends = edges[0::2], edges[1::2]
    best = int(np.argmax(ends - starts))
    return int(starts[best]), int(ends[best])


def interpolate(times_known, centers, quats, times) -> tuple[np.ndarray, np.ndarray]:
    """Centres linearly, rotations by slerp, at ``times`` (clamped to the known range)."""
    from scipy.spatial.transform import Rotation, Slerp

    times_known = np.asarray(times_known, float)
    t = np.clip(np.asarray(times, float), times_known[0], times_known[-1])
    centers = np.asarray(centers, float)
    c = np.stack([np.interp(t, times_known, centers[:, k]) for k in range(3)], 1)
    xyzw = Slerp(times_known, Rotation.from_quat(normalise(quats)[:, [1, 2, 3, 0]]))(t).as_quat()
    return c, sign_continuous(xyzw[:, [3, 0, 1, 2]])


def resample(times: np.ndarray, centers: np.ndarray, quats: np.ndarray, fps: float,
             max_gap_s: float = 0.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The path at exactly ``fps`` from its first to its last sample. Stretches longer
    than ``max_gap_s`` without a sample are cut and the longest run is kept: bridging a
    long gap by interpolation would invent motion."""
    times = np.asarray(times, float)
    if len(times) < 2:
        raise ValueError("a path needs at least two poses")
    breaks = np.flatnonzero(np.diff(times) > max_gap_s)
    bounds = np.r_[0, breaks + 1, len(times)]
    a, b = max(zip(bounds[:-1], bounds[1:]), key=lambda ab: times[ab[1] - 1] - times[ab[0]])
    times, centers, quats = times[a:b], np.asarray(centers)[a:b], np.asarray(quats)[a:b]
    ticks = times[0] + np.arange(int(np.floor((times[-1] - times[0]) * fps + 1e-9)) + 1) / fps
    ticks = np.minimum(ticks, times[-1])  # k/fps may overshoot the last time by an ulp
    c, q = interpolate(times, centers, quats, ticks)
    return ticks, c, q


def grid_segment(table: dict, fps: float):
    """The longest gap-free run of a trajectory table (``poses.io.read_trajectory_table``)
    on an exact 1/fps grid by the frames' own times. Video frames nearest 1/15-s ticks of
    a 24-fps video are 2/24 and 1/24 s apart in turn: ±25 % speed jitter that a filter
    would take for a bad path. Returns (first row, times, centres, quats, interpolated)."""
    a, b = longest_run(table["has_pose"])
    times, centers, quats = table["t"][a:b], table["centers"][a:b], table["quats"][a:b]
    interpolated = table["interpolated"][a:b]
    if len(times) >= 2:
        grid, centers, quats = resample(times, centers, quats, fps, max_gap_s=float("inf"))
        nearest = np.clip(np.searchsorted(times, grid - 1e-9), 0, len(times) - 1)
        times, interpolated = grid, interpolated[nearest]
    return a, times, centers, quats, interpolated
