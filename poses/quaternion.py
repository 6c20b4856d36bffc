"""Quaternions on (..., 4) arrays, (w, x, y, z), Hamilton convention.

Vectorised numpy for the hot loops (the UKF propagates 27 sigma points a step);
``scipy.spatial.transform.Rotation`` where speed does not matter.
"""
from __future__ import annotations

import numpy as np

# (a ⊗ b)_i = Σ_jk a_j b_k HAMILTON[j, k, i]: one matrix product for any batch shape.
HAMILTON = np.zeros((4, 4, 4))
for _j, _k, _i, _sign in [(0, 0, 0, 1), (1, 1, 0, -1), (2, 2, 0, -1), (3, 3, 0, -1),
                          (0, 1, 1, 1), (1, 0, 1, 1), (2, 3, 1, 1), (3, 2, 1, -1),
                          (0, 2, 2, 1), (1, 3, 2, -1), (2, 0, 2, 1), (3, 1, 2, 1),
                          (0, 3, 3, 1), (1, 2, 3, 1), (2, 1, 3, -1), (3, 0, 3, 1)]:
    HAMILTON[_j, _k, _i] = _sign
HAMILTON_16 = HAMILTON.reshape(16, 4)


def qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a, b = np.broadcast_arrays(np.asarray(a, float), np.asarray(b, float))
    outer = a[..., :, None] * b[..., None, :]
    return outer.reshape(*outer.shape[:-2], 16) @ HAMILTON_16


def qconj(q: np.ndarray) -> np.ndarray:
    return np.asarray(q, float) * np.array([1.0, -1.0, -1.0, -1.0])


def qexp(rotvec: np.ndarray) -> np.ndarray:
    """Axis-angle vector → unit quaternion."""
    angle = np.sqrt((rotvec * rotvec).sum(-1, keepdims=True))
    # sin(θ/2)/θ; at θ = 0 the vector part is 0 whatever the factor
    k = np.sin(0.5 * angle) / np.maximum(angle, 1e-300)
    return np.concatenate([np.cos(0.5 * angle), k * rotvec], -1)


def qlog(q: np.ndarray) -> np.ndarray:
    """Unit quaternion → axis-angle vector (shortest rotation)."""
    q = np.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2 * np.arctan2(s, q[..., :1])
    k = np.where(s > 1e-12, angle / np.where(s > 1e-12, s, 1.0), 2.0)
    return k * v


def normalise(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, float)
    return q / np.sqrt((q * q).sum(-1, keepdims=True))


def sign_continuous(quats: np.ndarray) -> np.ndarray:
    """Flip each quaternion to the hemisphere of its predecessor (q and −q are one
    rotation; filters and interpolation need them on one side)."""
    out = np.array(quats, float)
    for i in range(1, len(out)):
        if out[i] @ out[i - 1] < 0:
            out[i] = -out[i]
    return out


def to_matrix(quats: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions → (..., 3, 3) rotation matrices."""
    w, x, y, z = np.moveaxis(normalise(quats), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def from_matrix(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices → (..., 4) quaternions with w ≥ 0."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, float)
    xyzw = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()
    q = xyzw[:, [3, 0, 1, 2]]
    q = np.where(q[:, :1] < 0, -q, q)
    return q.reshape(*R.shape[:-2], 4)


def camera_from_colmap(q_w2c: np.ndarray, t_w2c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """COLMAP's world→camera ``(q, t)`` → camera centre ``C = −Rᵀt`` and the
    camera→world quaternion ``q⁻¹``; works on single poses and (N, ·) arrays."""
    q_w2c, t_w2c = np.asarray(q_w2c, float), np.asarray(t_w2c, float)
    R = to_matrix(q_w2c)
    centers = -np.einsum("...ji,...j->...i", R, t_w2c)
    return centers, qconj(normalise(q_w2c))


def colmap_from_camera(centers: np.ndarray, q_c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of ``camera_from_colmap``: world→camera ``(q, t = −R C)``."""
    q_w2c = qconj(normalise(q_c2w))
    R = to_matrix(q_w2c)
    return q_w2c, -np.einsum("...ij,...j->...i", R, np.asarray(centers, float))


def canonical(q: np.ndarray) -> np.ndarray:
    """q with w ≥ 0 (q and −q are one rotation; the pose tokenizer sees one of them).
    ``train.geometry.canonical`` is its torch twin."""
    q = np.asarray(q)
    return np.where(q[..., :1] < 0, -q, q)
