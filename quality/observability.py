"""Is a reconstruction's camera *translation* observable? Parallax and baseline, from the model.

SfM recovers a camera's rotation from how the image moves, but its translation only from
parallax: the part of the image motion that no rotation can explain (points at different
depths moving differently). A camera that mostly turns (a pan, a hover) has almost none,
and the mapper then returns positions that are smooth, fully registered and wrong (issue
12; ``bench/observability.py``: pans at 30–120°/s off by 11–28 % of the path, status
``ok``, UKF score fine). Nothing in the registered count or the reprojection error says
so; these numbers do:

- **de-rotated parallax** (the verdict's number): for frame pairs ``(i, i + d)``,
  ``d = 1, 2, 4, …``, the rotation that best maps one frame's bearing vectors (the
  undistorted keypoints of the points both frames see) onto the other's (Kabsch / Wahba);
  a point's de-rotated parallax is the largest angle left over in any pair.
  ``derotated_parallax_p90_deg`` is its 90th percentile over the points. It uses the
  keypoints and the camera model only, never the model's poses or 3-D points, so a
  reconstruction that invented a wrong translation cannot invent parallax with it.
- **triangulation angle** of each 3-D point: the largest angle between the rays from the
  cameras that observe it (COLMAP's definition): ``parallax_median_deg``,
  ``parallax_p90_deg``, the fractions of points at ≥ 2° and ≥ 5°. Informative on a
  sound model; on a wrong one it is the wrong translation's parallax (a 120°/s pan
  reconstructed with 28 % ATE showed a 12.9° 90th percentile against 0.38° de-rotated).
  COLMAP also drops points below ~1.5°, which censors it from below.
- **baseline over depth**: the camera centres' path length (``baseline_over_depth``),
  their largest distance from one another (``extent_over_depth``) and the median step
  between consecutive registered frames (``step_baseline_over_depth``), each divided by
  the median distance from a camera to the points it sees (scale-free).

``translation_observable`` ⇔ ``derotated_parallax_p90_deg ≥ MIN_DEROTATED_PARALLAX_DEG``,
the threshold calibrated on rendered stress clips with ground truth
(``bench/observability.py``, README "SfM presets"): it separates the clips whose
translation ATE exceeds 2 % of the path from the rest.

Pure numpy: ``observability`` takes camera centres, point positions, the (point, camera)
pairs of the tracks and optionally the observations' bearing vectors, so it runs on any
geometry; ``reconstruction_arrays`` reads those from a pycolmap ``Reconstruction``
(duck-typed: no pycolmap import here).
"""
from __future__ import annotations

import numpy as np

MIN_DEROTATED_PARALLAX_DEG = 2.4
"""Translation is observable when the 90th percentile of the points' de-rotated parallax
reaches this (degrees). Calibrated (bench/results/observability.json): the pans whose
translation ATE exceeded 2 % of the path stayed at or below 1.32° (the hovers' models
had no frame pair sharing enough points), the orbits and forward flights (ATE ≤ 0.1 %)
at or above 4.3°; 2.4° is the geometric middle of the gap."""
MIN_SHARED_POINTS = 12
"""A frame pair enters the de-rotated parallax only if it shares this many points."""

COLUMNS = ("derotated_parallax_median_deg", "derotated_parallax_p90_deg",
           "parallax_median_deg", "parallax_p90_deg", "parallax_fraction_2deg", "parallax_fraction_5deg",
           "baseline_over_depth", "extent_over_depth", "step_baseline_over_depth", "translation_observable")
"""What ``observability`` returns that the sfm rows (and the final manifest) keep."""
MEASURES = tuple(c for c in COLUMNS if c != "translation_observable")
"""The numbers behind the verdict: carried from sfm to ukf-threshold, which judges them
with its own (configurable) limit."""

_PAIR_BUDGET = 4_000_000
"""Ray pairs compared per chunk (memory: 8 bytes each)."""


def triangulation_angles(centers: np.ndarray, points: np.ndarray, track_point: np.ndarray,
                         track_camera: np.ndarray) -> np.ndarray:
    """Per point, the largest angle (degrees) between the rays from two of its observing
    cameras to it; NaN for a point seen by fewer than two cameras.

    ``track_point[k]``, ``track_camera[k]``: the k-th observation, as indices into
    ``points`` and ``centers``."""
    centers, points = np.asarray(centers, float), np.asarray(points, float)
    track_point, track_camera = np.asarray(track_point, np.int64), np.asarray(track_camera, np.int64)
    if track_point.shape != track_camera.shape:
        raise ValueError(f"track_point and track_camera differ in length ({len(track_point)} vs {len(track_camera)})")
    angles = np.full(len(points), np.nan)
    if not len(track_point):
        return angles
    if track_point.min() < 0 or track_point.max() >= len(points):
        raise ValueError(f"track_point indexes a point outside 0..{len(points) - 1}")
    if track_camera.min() < 0 or track_camera.max() >= len(centers):
        raise ValueError(f"track_camera indexes a camera outside 0..{len(centers) - 1}")
    order = np.argsort(track_point, kind="stable")
    pt, cam = track_point[order], track_camera[order]
    rays = points[pt] - centers[cam]
    rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-300)
    ids, starts, lengths = np.unique(pt, return_index=True, return_counts=True)
    # Points grouped by track length L: an (n, L, 3) block, its (n, L, L) ray cosines, the
    # smallest cosine is the widest pair. Exact, and vectorised per length.
    for length in np.unique(lengths):
        if length < 2:
            continue
        sel = np.flatnonzero(lengths == length)
        per_chunk = max(1, _PAIR_BUDGET // (length * length))
        for a in range(0, len(sel), per_chunk):
            chunk = sel[a:a + per_chunk]
            block = rays[starts[chunk, None] + np.arange(length)]  # (n, L, 3)
            cos = np.einsum("nid,njd->nij", block, block).reshape(len(chunk), -1).min(1)
            angles[ids[chunk]] = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return angles


def derotated_parallax(bearings: np.ndarray, track_point: np.ndarray, track_camera: np.ndarray,
                       n_points: int, min_shared: int = MIN_SHARED_POINTS) -> np.ndarray:
    """Per point, the largest angle (degrees) between its bearing in frame ``j`` and its
    bearing in frame ``i`` turned by the best rotation from ``i`` to ``j``, over the frame
    pairs ``(i, i + d)``, ``d = 1, 2, 4, …`` that share at least ``min_shared`` points:
    the parallax no rotation explains. NaN for a point in no such pair.

    ``bearings[k]``: unit vector towards the k-th observation's keypoint in its camera's
    frame (undistorted); camera indices follow time order."""
    bearings = np.asarray(bearings, float)
    track_point, track_camera = np.asarray(track_point, np.int64), np.asarray(track_camera, np.int64)
    if bearings.shape != (len(track_point), 3):
        raise ValueError(f"bearings must be (observations, 3) = ({len(track_point)}, 3), got {bearings.shape}")
    out = np.full(n_points, np.nan)
    if not len(track_point):
        return out
    n_cameras = int(track_camera.max()) + 1
    # per camera: its observed point ids (sorted, each once: a merged track can hold two
    # observations of a point in one image; the first is kept) and their bearings' rows
    per_camera = []
    for k in range(n_cameras):
        rows = np.flatnonzero(track_camera == k)
        ids, first = np.unique(track_point[rows], return_index=True)
        per_camera.append((ids, rows[first]))
    d = 1
    while d < n_cameras:
        for i in range(n_cameras - d):
            (pi, ri), (pj, rj) = per_camera[i], per_camera[i + d]
            common, ai, aj = np.intersect1d(pi, pj, assume_unique=True, return_indices=True)
            if len(common) < max(min_shared, 3):
                continue
            bi, bj = bearings[ri[ai]], bearings[rj[aj]]
            U, _, Vt = np.linalg.svd(bj.T @ bi)  # Kabsch: R = argmin Σ |bj − R bi|²
            R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
            residual = np.degrees(np.arccos(np.clip(np.einsum("nk,nk->n", bj, bi @ R.T), -1.0, 1.0)))
            out[common] = np.fmax(out[common], residual)
        d *= 2
    return out


def observability(centers: np.ndarray, points: np.ndarray, track_point: np.ndarray, track_camera: np.ndarray,
                  bearings: np.ndarray | None = None,
                  min_derotated_parallax_deg: float = MIN_DEROTATED_PARALLAX_DEG) -> dict:
    """Parallax and baseline numbers of a model and the ``translation_observable`` verdict.

    ``centers``: (M, 3) camera centres of the registered frames **in time order** (path
    length, steps and frame pairs follow it); ``points``: (P, 3); ``track_point`` /
    ``track_camera``: one entry per observation (indices into ``points`` / ``centers``);
    ``bearings``: (observations, 3) unit vectors towards each observation's keypoint in
    its camera's frame. Without bearings they are the model's own rays (its rotations
    taken as exact): fine for known geometry, the reconstruction adapter passes the
    keypoints'. Too little to judge (under 2 cameras or no point seen twice) gives NaN
    numbers and ``False``."""
    from scipy.spatial.distance import pdist

    centers, points = np.asarray(centers, float), np.asarray(points, float)
    track_point, track_camera = np.asarray(track_point, np.int64), np.asarray(track_camera, np.int64)
    out = {c: float("nan") for c in COLUMNS}
    out.update(translation_observable=False, points_used=0, median_depth=float("nan"), path_length=float("nan"))
    angles = triangulation_angles(centers, points, track_point, track_camera)
    seen = np.isfinite(angles)
    if len(centers) < 2 or not seen.any():
        return out
    if bearings is None:  # camera frames aligned with the world: rays are the bearings
        bearings = points[track_point] - centers[track_camera]
        bearings = bearings / np.maximum(np.linalg.norm(bearings, axis=1, keepdims=True), 1e-300)
    free = derotated_parallax(bearings, track_point, track_camera, len(points))
    free = free[np.isfinite(free)]
    a = angles[seen]
    depths = np.linalg.norm(points[track_point] - centers[track_camera], axis=1)
    depth = float(np.median(depths[seen[track_point]]))
    steps = np.linalg.norm(np.diff(centers, axis=0), axis=1)
    out.update(
        parallax_median_deg=float(np.median(a)), parallax_p90_deg=float(np.quantile(a, 0.9)),
        parallax_fraction_2deg=float((a >= 2.0).mean()), parallax_fraction_5deg=float((a >= 5.0).mean()),
        points_used=int(seen.sum()), median_depth=depth, path_length=float(steps.sum()))
    if depth > 0:
        out.update(baseline_over_depth=float(steps.sum()) / depth,
                   extent_over_depth=float(pdist(centers).max()) / depth,
                   step_baseline_over_depth=float(np.median(steps)) / depth)
    if len(free):
        out.update(derotated_parallax_median_deg=float(np.median(free)),
                   derotated_parallax_p90_deg=float(np.quantile(free, 0.9)))
        out["translation_observable"] = bool(out["derotated_parallax_p90_deg"] >= min_derotated_parallax_deg)
    return out


def observable_verdict(measured: dict, min_derotated_parallax_deg: float = MIN_DEROTATED_PARALLAX_DEG) -> bool | None:
    """The verdict from a row's numbers (``observability``'s, or a manifest row's): None
    when all are missing (a model made before they existed: unknown, not judged); a NaN,
    or a missing parallax beside other numbers that were measured (a row stores NaN as
    null: no frame pair shared enough points), is unobservable."""
    value = measured.get("derotated_parallax_p90_deg")
    if value is None:
        return False if any(measured.get(c) is not None for c in MEASURES) else None
    return bool(np.isfinite(value) and value >= min_derotated_parallax_deg)


def verdict_reason(measured: dict, min_derotated_parallax_deg: float = MIN_DEROTATED_PARALLAX_DEG) -> str:
    """Why a path is unobservable, in words with its number (a row's ``reason``)."""
    value = measured.get("derotated_parallax_p90_deg")
    if value is None or not np.isfinite(value):
        return "translation unobservable: no two frames share enough points to measure parallax"
    return (f"translation unobservable: 90 % of the points show under {value:.2f}° of parallax once "
            f"the rotation between frames is removed (needs ≥ {min_derotated_parallax_deg:g}°)")


def reconstruction_arrays(rec) -> dict:
    """From a pycolmap ``Reconstruction``: registered image names sorted (frame names are
    zero-padded indices, so this is time order), their camera centres and world→camera
    rotations, the 3-D points, the first camera's mean focal length, and per observation
    by a registered image its (point, camera) indices and the unit bearing of its keypoint
    in the camera's frame (undistorted by the camera model)."""
    images = sorted((img for img in rec.images.values() if img.has_pose), key=lambda img: img.name)
    point_index = {pid: k for k, pid in enumerate(rec.points3D)}
    points = np.array([p.xyz for p in rec.points3D.values()], float).reshape(-1, 3)
    track_point, track_camera, bearings = [], [], []
    for k, img in enumerate(images):
        observed = [(p.xy, p.point3D_id) for p in img.points2D if p.has_point3D() and p.point3D_id in point_index]
        if not observed:
            continue
        xy = np.array([o[0] for o in observed], float)
        plane = np.asarray(rec.cameras[img.camera_id].cam_from_img(xy), float).reshape(-1, 2)
        ray = np.c_[plane, np.ones(len(plane))]
        bearings.append(ray / np.linalg.norm(ray, axis=1, keepdims=True))
        track_point += [point_index[o[1]] for o in observed]
        track_camera += [k] * len(observed)
    return {"names": [img.name for img in images],
            "centers": np.array([img.projection_center() for img in images], float).reshape(-1, 3),
            "rotations": np.array([img.cam_from_world().rotation.matrix() for img in images],
                                  float).reshape(-1, 3, 3),
            "focal_px": float(next(iter(rec.cameras.values())).mean_focal_length()) if rec.cameras else 1.0,
            "points": points, "track_point": np.array(track_point, np.int64),
            "track_camera": np.array(track_camera, np.int64),
            "bearings": np.concatenate(bearings) if bearings else np.zeros((0, 3))}


def reconstruction_observability(rec, arrays: dict | None = None, **limits) -> dict:
    """``observability`` of a pycolmap ``Reconstruction`` (keypoint bearings included);
    ``arrays``: its ``reconstruction_arrays`` when the caller has them already."""
    a = arrays if arrays is not None else reconstruction_arrays(rec)
    return observability(a["centers"], a["points"], a["track_point"], a["track_camera"], a["bearings"], **limits)


def row_columns() -> dict:
    """Arrow types of ``COLUMNS`` for a stage's ``columns`` (nullable: null is unknown)."""
    import pyarrow as pa

    return {c: pa.bool_() if c == "translation_observable" else pa.float64() for c in COLUMNS}


def row_values(measured: dict | None) -> dict:
    """``COLUMNS`` of an ``observability`` result as row values: NaN becomes null, and no
    result at all (an older model) gives nulls: unknown, not unobservable."""
    measured = measured or {}
    out = {}
    for c in COLUMNS:
        value = measured.get(c)
        if c == "translation_observable":
            out[c] = None if value is None else bool(value)
        else:
            out[c] = None if value is None or not np.isfinite(value) else float(value)
    return out
