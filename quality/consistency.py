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

Neighbouring pairs cannot see a wrong focal length: on a pure pan the rotation between two
frames and the two-view geometry of their keypoints are both read through the same lens,
so a focal length 1.5 % long gives each step ≈ 1.5 % too little turn, every pair agrees,
and after a 960° pan the model is 9–13° off (the 120°/s stress pan; seen in a fresh-clone
suite, issue 21). Frames that look the same way again after the camera turned away can:
their relative rotation is small and read almost without the lens, while the model's
carries the whole turn's error. ``revisit_pairs`` finds them in a model; the sfm stage
matches them (sequential matching never did), maps again with them, and
``revisit_disagreement`` is the check on the result.

A model can also have right rotations and no structure at all: a hover (±0.2 m at 50 m)
gives every pair of frames a homography and no parallax, COLMAP verifies them all as
PLANAR_OR_PANORAMIC, and the global mapper averages their rotations into a model of 0
3-D points (0.01° per step off the rendered truth) that the structure checks call
suspect. ``pair_rotation_fit`` reads such a model against the verified pairs themselves
(their inlier matches, not 3-D tracks): how far the model's rotations are from each
pair's own, and how much parallax the pairs show once that rotation is taken out. A model
that agrees and whose pairs have no parallax is a rotation-only model (the sfm stage:
``rotation_only_check``): its rotations are measured, its translation is not.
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
REVISIT_AWAY_DEG = 90.0
"""A camera has turned away from a view when its optical axis is this far from it."""
REVISIT_BACK_DEG = 30.0
"""... and is back when its axis is within this of the view again."""
MAX_REVISIT_PAIRS = 200
"""Pairs matched and compared per model at most (evenly spaced over the clip)."""
MAX_REVISIT_DISAGREEMENT_DEG = 1.6
"""Median over the revisit pairs above this: the model's rotations are suspect. The same
bound as neighbours' (a rotation against the two-view geometry of one pair). On the 120°/s
stress pan (270×480, 8 s): the sound models 0.16–0.18° (0.79° before they were mapped with
their revisits); the same matches mapped with the focal length held 2 % or 3 % long 2.5°
and 2.6° (up to 14.5° off the rendered truth, the neighbours agreeing to 0.16–0.22°), 1.5 %
long 2.5–10.6°, 1.5 % short 4.2° (README "Views a turn brings back")."""


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation closest to the 3×3 matrix ``M`` (Frobenius norm; SVD with det = +1)."""
    U, _, Vt = np.linalg.svd(M)
    return U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt


def kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rotation R minimising Σ |b − R a|² (rows of ``a``, ``b``: unit bearings)."""
    return nearest_rotation(b.T @ a)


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
        candidates = [kabsch(a, b), _essential_rotation(a, b, focal_px)]
        angles.append(min(_angle_deg(R @ model.T) for R in candidates if R is not None))
    if not angles:
        return {"pairs": 0, "median_deg": float("nan"), "max_deg": float("nan")}
    return {"pairs": len(angles), "median_deg": float(np.median(angles)), "max_deg": float(np.max(angles))}


def revisit_pairs(rotations: np.ndarray, min_gap: int, most: int | None = MAX_REVISIT_PAIRS) -> list[tuple[int, int]]:
    """Pairs (a, b) of cameras in time order, more than ``min_gap`` apart, where camera b
    looks within ``REVISIT_BACK_DEG`` of camera a's view after some camera between them
    looked ``REVISIT_AWAY_DEG`` or more away from it (a pan or orbit that came round);
    at most ``most`` (None: all), evenly spaced. ``rotations``: (M, 3, 3) world→camera."""
    axes = np.asarray(rotations, float)[:, 2, :]  # each camera's optical axis in the world
    back, away = np.cos(np.radians(REVISIT_BACK_DEG)), np.cos(np.radians(REVISIT_AWAY_DEG))
    pairs = []
    for a in range(len(axes) - 1):
        cos = axes[a + 1:] @ axes[a]
        turned_away = np.minimum.accumulate(cos) <= away  # some camera up to here looked away
        b = np.flatnonzero(turned_away & (cos >= back) & (np.arange(1, len(cos) + 1) > min_gap)) + a + 1
        pairs += [(a, int(k)) for k in b]
    if most is not None and len(pairs) > most:
        pairs = [pairs[k] for k in np.linspace(0, len(pairs) - 1, most).round().astype(int)]
    return pairs


def revisit_disagreement(rotations: np.ndarray, pair_bearings: dict, focal_px: float,
                         min_shared: int = MIN_SHARED_POINTS) -> dict:
    """Per revisit pair (a, b) with at least ``min_shared`` verified matches: the angle
    between the model's relative rotation and the closer of the two-view estimates (as in
    ``rotation_disagreement``). ``pair_bearings[(a, b)]``: the matches' unit bearings in
    camera a and in camera b, (N, 3) each. Returns ``pairs``, ``median_deg``, ``max_deg``
    (NaN: no pair)."""
    rotations = np.asarray(rotations, float)
    angles = []
    for (a, b), (in_a, in_b) in sorted(pair_bearings.items()):
        if len(in_a) < min_shared:
            continue
        model = rotations[b] @ rotations[a].T
        candidates = [kabsch(in_a, in_b), _essential_rotation(in_a, in_b, focal_px)]
        angles.append(min(_angle_deg(R @ model.T) for R in candidates if R is not None))
    if not angles:
        return {"pairs": 0, "median_deg": float("nan"), "max_deg": float("nan")}
    return {"pairs": len(angles), "median_deg": float(np.median(angles)), "max_deg": float(np.max(angles))}


MIN_PAIR_COVERAGE = 0.9
"""A rotation-only model needs a verified pair between at least this share of its
consecutive frames (the chain its rotations hang on)."""


def pair_rotation_fit(rotations: np.ndarray, pair_bearings: dict,
                      min_shared: int = MIN_SHARED_POINTS) -> dict:
    """Per verified pair (a, b) with ``min_shared`` inlier matches (``pair_bearings[(a, b)]``:
    their unit bearings in camera a and in camera b): the angle between the model's
    relative rotation and the best rotation between the two sets of bearings (Kabsch: exact
    when the camera only turns), and the angles the bearings still differ by after that
    rotation (parallax plus noise). Returns ``pairs``, ``consecutive`` (pairs with
    b = a + 1), ``median_deg``, ``max_deg``, and ``parallax_p90_deg`` / ``parallax_median_deg``:
    the largest / the median, over the pairs, of each pair's 90th-percentile leftover angle
    (the widest pair decides, as a point's widest pair does in
    ``observability.derotated_parallax``; NaN: no pair)."""
    rotations = np.asarray(rotations, float)
    angles, parallax, consecutive = [], [], 0
    for (a, b), (in_a, in_b) in sorted(pair_bearings.items()):
        if len(in_a) < min_shared:
            continue
        R = kabsch(in_a, in_b)
        angles.append(_angle_deg(R @ (rotations[b] @ rotations[a].T).T))
        left = np.degrees(np.arccos(np.clip(np.sum((in_a @ R.T) * in_b, axis=1), -1.0, 1.0)))
        parallax.append(float(np.percentile(left, 90)))
        consecutive += b == a + 1
    if not angles:
        return {"pairs": 0, "consecutive": 0, "median_deg": float("nan"), "max_deg": float("nan"),
                "parallax_p90_deg": float("nan"), "parallax_median_deg": float("nan")}
    return {"pairs": len(angles), "consecutive": consecutive, "median_deg": float(np.median(angles)),
            "max_deg": float(np.max(angles)), "parallax_p90_deg": float(np.max(parallax)),
            "parallax_median_deg": float(np.median(parallax))}


def average_rotations(turns: dict, count: int, rounds: int = 20,
                      max_disagreement_deg: float = MAX_ROTATION_DISAGREEMENT_DEG) -> np.ndarray | None:
    """World→camera rotations of ``count`` frames (frame 0: the world's axes) from relative
    ones: ``turns[(i, j)] = (R, weight)``, R taking camera i's bearings to camera j's.
    Each frame in turn is placed where its pairs to earlier frames agree: of the rotations
    they give it, the one most others are within ``max_disagreement_deg`` of (then the
    heaviest such group), averaged with those. A pair off that start by more (a false match between look-alike
    views) is dropped; then each frame is set to the weighted mean of what its remaining
    pairs say, ``rounds`` sweeps (chordal L2 averaging; Hartley et al., "Rotation
    averaging", IJCV 2013). None when some frame has no pair to an earlier one."""
    rotations = [np.eye(3)]
    for j in range(1, count):
        offers = [(w, R @ rotations[i]) for (i, k), (R, w) in turns.items() if k == j]
        if not offers:
            return None
        agree = [[(w, C) for w, C in offers if _angle_deg(C @ D.T) <= max_disagreement_deg] for _, D in offers]
        best = max(agree, key=lambda group: (len(group), sum(w for w, _ in group)))  # most pairs, then weight
        rotations.append(nearest_rotation(sum(w * C for w, C in best)))
    rotations = np.array(rotations)
    pairs_of = {k: [] for k in range(count)}  # per frame: (other frame, its turn to this one, weight)
    for (i, j), (R, w) in turns.items():
        if _angle_deg(R @ (rotations[j] @ rotations[i].T).T) <= max_disagreement_deg:
            pairs_of[j].append((i, R, w))
            pairs_of[i].append((j, R.T, w))
    for _ in range(rounds):
        for k in range(1, count):
            if pairs_of[k]:
                rotations[k] = nearest_rotation(sum(w * (R @ rotations[other]) for other, R, w in pairs_of[k]))
    return rotations


def reconstruction_rotation_disagreement(rec, arrays: dict | None = None) -> dict:
    """``rotation_disagreement`` of a pycolmap ``Reconstruction`` (registered images in
    name order, which is time order for the sfm stage's zero-padded frame names);
    ``arrays``: its ``reconstruction_arrays`` when the caller has them already."""
    a = arrays if arrays is not None else reconstruction_arrays(rec)
    return rotation_disagreement(a["rotations"], a["bearings"], a["track_point"], a["track_camera"], a["focal_px"])
