"""Sim(3) alignment and the absolute trajectory error (ATE) of camera paths."""
from __future__ import annotations

import numpy as np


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
    est_R, gt_R = np.asarray(est_R_c2w, float), np.asarray(gt_R_c2w, float)
    U, _, Vt = np.linalg.svd(np.einsum("nij,nkj->ik", gt_R, est_R))
    R_rot = U @ np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    delta = np.einsum("nji,jk,nkl->nil", gt_R, R_rot, est_R)
    angles = np.degrees(np.arccos(np.clip((np.trace(delta, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    return {"ate_rmse": rmse, "path_length": length,
            "ate_pct": 100 * rmse / length if length > 0 else float("inf"),
            "rot_err_deg": float(np.mean(angles)), "scale": s}
