"""Pose maths shared by the SfM and trajectory stages. Quaternions are (w, x, y, z)."""
from __future__ import annotations

import numpy as np


def qvec_to_rotmat(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def rotmat_to_qvec(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return q if q[0] >= 0 else -q


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True):
    """s, R, t minimising ‖dst − (s R src + t)‖² (Umeyama 1991). src, dst: (N, 3)."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    var = (xs ** 2).sum() / len(src)
    s = float(np.trace(np.diag(D) @ S) / var) if with_scale and var > 0 else 1.0
    t = mu_d - s * R @ mu_s
    return s, R, t


def path_length(centers: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(centers, axis=0), axis=1).sum())


def trajectory_error(est_centers, est_R_c2w, gt_centers, gt_R_c2w) -> dict:
    """ATE of camera centres after Sim(3) (Umeyama) alignment: RMSE, and % of the
    ground-truth path length; mean rotation error in degrees after rotation alignment."""
    est_centers, gt_centers = np.asarray(est_centers, float), np.asarray(gt_centers, float)
    s, R, t = umeyama(est_centers, gt_centers)
    aligned = (s * (R @ est_centers.T)).T + t
    rmse = float(np.sqrt(((aligned - gt_centers) ** 2).sum(1).mean()))
    length = path_length(gt_centers)
    # Centres alone leave the rotation about a straight path free, so orientations are
    # aligned on their own: the chordal mean of Rg Reᵀ.
    M = sum(Rg @ Re.T for Re, Rg in zip(est_R_c2w, gt_R_c2w))
    U, _, Vt = np.linalg.svd(M)
    R_rot = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    angles = []
    for Re, Rg in zip(est_R_c2w, gt_R_c2w):
        delta = Rg.T @ (R_rot @ Re)
        angles.append(np.degrees(np.arccos(np.clip((np.trace(delta) - 1) / 2, -1, 1))))
    return {"ate_rmse": rmse, "path_length": length,
            "ate_pct": 100 * rmse / length if length > 0 else float("inf"),
            "rot_err_deg": float(np.mean(angles)), "scale": s}


def interpolate_poses(times_known, centers, R_c2w, times_all):
    """Centres linearly, rotations by slerp, at times_all (inside the known range)."""
    from scipy.spatial.transform import Rotation, Slerp

    times_known = np.asarray(times_known, float)
    t = np.clip(np.asarray(times_all, float), times_known[0], times_known[-1])
    c = np.stack([np.interp(t, times_known, np.asarray(centers)[:, k]) for k in range(3)], 1)
    rots = Slerp(times_known, Rotation.from_matrix(np.asarray(R_c2w)))(t).as_matrix()
    return c, rots
