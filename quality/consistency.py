"""Do a reconstruction's rotations agree with what each pair of neighbouring frames says alone?

A global bundle adjustment can settle in a wrong basin that registers every frame with a
small reprojection error: a 10 m/s forward flight (true turn ≈ 0.1° per keyframe step)
came out turning 4–5° per step (17° off in all, translation ATE 5 %; issue 12,
bench/cache/stress forward10 seed 1). Nothing in the model's own statistics said so. The
frames did: the relative rotation that the two-view geometry of two consecutive
registered frames gives on its own — from the keypoints the two share, with the model's
lens — disagreed with the model's by a median 3.8°, against at most 0.70° on every sound
model of the calibration set (pans, orbits, forward flights, an FPV roll, snow; both
``fast`` and the ladder's models).

Per pair, two estimates and the closer one counts: the essential matrix (USAC, then
``recoverPose``), exact for a translating camera but degenerate for a pure rotation, and
the best rotation between the two sets of bearings (Kabsch), exact for a pure rotation
and biased by parallax otherwise. A sound model agrees with at least one of them.
"""
from __future__ import annotations

import numpy as np

from quality.observability import reconstruction_arrays

MIN_SHARED_POINTS = 30
"""A pair of neighbouring frames is compared only if they share this many 3-D points."""
MAX_ROTATION_DISAGREEMENT_DEG = 1.6
"""Median over the pairs above this: the model's rotations are suspect. Calibrated on the
rendered stress clips (bench/cache/stress models): sound models 0.02–0.70°, the wrong
forward flight 3.81°; 1.6° is about the geometric middle of the gap (1.63°)."""


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def _kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rotation R minimising Σ |b − R a|² (rows of ``a``, ``b``: unit bearings)."""
    U, _, Vt = np.linalg.svd(b.T @ a)
    return U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt


def _essential_rotation(a: np.ndarray, b: np.ndarray, focal_px: float) -> np.ndarray | None:
    """Relative rotation (frame a → frame b) from the essential matrix of the two views'
    normalised image points; None when RANSAC finds no model."""
    import cv2

    xa, xb = a[:, :2] / a[:, 2:], b[:, :2] / b[:, 2:]
    # USAC with local optimisation: plain RANSAC's minimal-sample model was off by up to
    # 0.5° on noise-free-ish forward motion, USAC_ACCURATE by 0.02°. Threshold: one pixel
    # in normalised units; a fixed seed: the same model every run.
    cv2.setRNGSeed(0)
    E, mask = cv2.findEssentialMat(xa, xb, np.eye(3), method=cv2.USAC_ACCURATE, prob=0.999,
                                   threshold=1.0 / max(focal_px, 1.0))
    if E is None or E.shape[1:] != (3,) or len(E) < 3:
        return None
    _, R, _, _ = cv2.recoverPose(E[:3], xa, xb, np.eye(3), mask=mask)
    return R


def rotation_disagreement(rotations: np.ndarray, bearings: np.ndarray, track_point: np.ndarray,
                          track_camera: np.ndarray, focal_px: float,
                          min_shared: int = MIN_SHARED_POINTS) -> dict:
    """Per pair of consecutive cameras (time order) sharing ``min_shared`` points: the angle
    between the model's relative rotation and the closer of the two-view estimates.

    ``rotations``: (M, 3, 3) world→camera rotations; ``bearings[k]``: unit vector towards
    the k-th observation's keypoint in camera ``track_camera[k]``'s frame, of point
    ``track_point[k]``. Returns ``pairs``, ``median_deg`` and ``max_deg`` (NaN: no pair)."""
    rotations = np.asarray(rotations, float)
    bearings = np.asarray(bearings, float)
    track_point, track_camera = np.asarray(track_point, np.int64), np.asarray(track_camera, np.int64)
    per_camera = []
    for k in range(len(rotations)):
        rows = np.flatnonzero(track_camera == k)
        ids, first = np.unique(track_point[rows], return_index=True)
        per_camera.append((ids, rows[first]))
    angles = []
    for i in range(len(rotations) - 1):
        (pi, ri), (pj, rj) = per_camera[i], per_camera[i + 1]
        _, ai, aj = np.intersect1d(pi, pj, assume_unique=True, return_indices=True)
        if len(ai) < min_shared:
            continue
        a, b = bearings[ri[ai]], bearings[rj[aj]]
        model = rotations[i + 1] @ rotations[i].T  # camera i → camera i+1
        candidates = [_kabsch(a, b), _essential_rotation(a, b, focal_px)]
        angles.append(min(_angle_deg(R @ model.T) for R in candidates if R is not None))
    if not angles:
        return {"pairs": 0, "median_deg": float("nan"), "max_deg": float("nan")}
    return {"pairs": len(angles), "median_deg": float(np.median(angles)), "max_deg": float(np.max(angles))}


def reconstruction_rotation_disagreement(rec, arrays: dict | None = None) -> dict:
    """``rotation_disagreement`` of a pycolmap ``Reconstruction`` (registered images in
    name order, which is time order for the sfm stage's zero-padded frame names);
    ``arrays``: its ``reconstruction_arrays`` when the caller has them already."""
    a = arrays if arrays is not None else reconstruction_arrays(rec)
    return rotation_disagreement(a["rotations"], a["bearings"], a["track_point"], a["track_camera"], a["focal_px"])
