"""quality.consistency: a model's rotations against each neighbouring pair's own geometry,
and against the views a turn brings back."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from quality.consistency import (MAX_REVISIT_DISAGREEMENT_DEG, MAX_ROTATION_DISAGREEMENT_DEG, REVISIT_AWAY_DEG,
                                 REVISIT_BACK_DEG, revisit_disagreement, revisit_pairs, rotation_disagreement)

FOCAL_PX = 430.0


def observe(centers, R_wc, points, rng, pixel_noise=0.3, lens_error=0.0):
    """Bearings of every point in front of every camera (keypoint noise in pixels), as
    (bearings, track_point, track_camera); ``lens_error``: the bearings read through a
    focal length that much too long."""
    bearings, track_point, track_camera = [], [], []
    for k, (c, R) in enumerate(zip(centers, R_wc)):
        rays = (points - c) @ R.T  # world → camera k
        front = np.flatnonzero(rays[:, 2] > 1.0)
        xy = rays[front, :2] / rays[front, 2:] + rng.normal(0, pixel_noise / FOCAL_PX, (len(front), 2))
        inside = np.flatnonzero((np.abs(xy[:, 0]) < 0.75) & (np.abs(xy[:, 1]) < 0.42))
        b = np.c_[xy[inside] / (1 + lens_error), np.ones(len(inside))]
        bearings.append(b / np.linalg.norm(b, axis=1, keepdims=True))
        track_point += list(front[inside])
        track_camera += [k] * len(inside)
    return np.concatenate(bearings), np.array(track_point), np.array(track_camera)


def scene(rng):
    """Rough ground below and ahead of cameras flying along +z (camera axes: x right,
    y down, z forward), 40–200 m away."""
    return np.c_[rng.uniform(-120, 120, 4000), rng.uniform(5, 40, 4000), rng.uniform(40, 260, 4000)]


def rotations_about_y(step_deg, n):
    """World→camera rotations of a camera turning ``step_deg`` per frame about its y axis."""
    return Rotation.from_euler("y", np.arange(n)[:, None] * float(step_deg), degrees=True).inv().as_matrix()


def test_sound_rotations_agree_for_a_forward_flight_and_for_a_pan():
    rng = np.random.default_rng(0)
    points = scene(rng)
    n = 16
    # forward at 3.3 m per keyframe, turning gently: the essential matrix holds
    forward = np.c_[np.zeros(n), np.zeros(n), np.arange(n) * 3.3]
    R = rotations_about_y(0.2, n)
    result = rotation_disagreement(R, *observe(forward, R, points, rng), FOCAL_PX)
    assert result["pairs"] == n - 1 and result["median_deg"] < 0.1
    # turning on the spot, 4° per frame: no translation, so the essential matrix is
    # degenerate; the bearings' own best rotation holds
    still = np.zeros((n, 3))
    R = rotations_about_y(4.0, n)
    result = rotation_disagreement(R, *observe(still, R, points, rng), FOCAL_PX)
    assert result["pairs"] == n - 1 and result["median_deg"] < 0.1


def test_rotations_that_drift_from_what_the_frames_show_are_caught():
    """The failure seen on a rendered forward flight: the model turns ~4° per step while
    the camera flew straight. Bearings from the truth, rotations from the wrong model."""
    rng = np.random.default_rng(1)
    points = scene(rng)
    n = 16
    forward = np.c_[np.zeros(n), np.zeros(n), np.arange(n) * 3.3]
    truth = rotations_about_y(0.0, n)
    observed = observe(forward, truth, points, rng)
    wrong = rotations_about_y(4.0, n)
    result = rotation_disagreement(wrong, *observed, FOCAL_PX)
    assert result["median_deg"] == pytest.approx(4.0, abs=0.3)
    assert result["median_deg"] > MAX_ROTATION_DISAGREEMENT_DEG
    # pairs that share too few points are not compared
    none = rotation_disagreement(wrong, *observed, FOCAL_PX, min_shared=10**6)
    assert none["pairs"] == 0 and np.isnan(none["median_deg"])


def around(rng):
    """Ground all round a camera on the spot (a pan sees every side), 40–200 m away."""
    azimuth, distance = rng.uniform(0, 2 * np.pi, 8000), rng.uniform(40, 200, 8000)
    return np.c_[distance * np.sin(azimuth), rng.uniform(5, 40, 8000), distance * np.cos(azimuth)]


def pair_bearings(pairs, bearings, track_point, track_camera):
    """Per pair, the bearings of the points both cameras see (the verified matches)."""
    found = {}
    for a, b in pairs:
        in_a, in_b = np.flatnonzero(track_camera == a), np.flatnonzero(track_camera == b)
        _, ia, ib = np.intersect1d(track_point[in_a], track_point[in_b], return_indices=True)
        found[(a, b)] = (bearings[in_a[ia]], bearings[in_b[ib]])
    return found


def test_revisit_pairs_are_the_views_a_turn_brings_back_and_only_those():
    R = rotations_about_y(8.0, 90)  # 720°: twice round
    pairs = revisit_pairs(R, min_gap=20, most=None)
    axes = R[:, 2, :]
    assert pairs and all(b - a > 20 for a, b in pairs)
    for a, b in pairs:
        assert np.degrees(np.arccos(np.clip(axes[a] @ axes[b], -1, 1))) <= REVISIT_BACK_DEG + 1e-9
        between = axes[a + 1:b] @ axes[a]
        assert between.min() <= np.cos(np.radians(REVISIT_AWAY_DEG)) + 1e-9
    # every frame of the first turn comes back in the second (45 frames a turn, ±3 within 30°)
    assert {a for a, _ in pairs} >= set(range(45))
    assert len(revisit_pairs(R, min_gap=20, most=50)) == 50
    # a 240° pan never looks the same way again after looking away; nor does a forward flight
    assert revisit_pairs(rotations_about_y(8.0, 30), min_gap=0) == []
    assert revisit_pairs(rotations_about_y(0.2, 300), min_gap=0) == []


def test_a_focal_error_the_neighbours_cannot_see_shows_where_the_pan_comes_round():
    """The failure of the 120°/s stress pan: a lens 1.5 % too long makes each step turn
    1.5 % too little; each neighbouring pair agrees with its own geometry (read through the
    same lens), and a turn later the model is 5° off."""
    rng = np.random.default_rng(2)
    points = around(rng)
    n, step, error = 60, 8.0, 0.015  # 480°
    still = np.zeros((n, 3))
    truth = rotations_about_y(step, n)
    for lens_error, model in ((0.0, truth), (error, rotations_about_y(step * (1 - error), n))):
        observed = observe(still, truth, points, rng, lens_error=lens_error)
        neighbours = rotation_disagreement(model, *observed, FOCAL_PX)
        assert neighbours["pairs"] == n - 1 and neighbours["median_deg"] < 0.2, neighbours
        pairs = revisit_pairs(model, min_gap=20)
        revisits = revisit_disagreement(model, pair_bearings(pairs, *observed), FOCAL_PX)
        assert revisits["pairs"] == len(pairs) > 10
        if lens_error:  # ≈ the turn between the two (≥ 330°) times the error
            assert revisits["median_deg"] == pytest.approx(360 * error, rel=0.2), revisits
            assert revisits["median_deg"] > MAX_REVISIT_DISAGREEMENT_DEG
        else:
            assert revisits["median_deg"] < 0.2, revisits
    assert revisit_disagreement(model, {}, FOCAL_PX)["pairs"] == 0


def test_a_hover_has_no_parallax_to_find_and_its_rotations_are_read_from_its_pairs():
    """``pair_rotation_fit``, what decides a rotation-only model (a hover): the pairs of a
    camera that sways ±0.2 m 50 m up show almost no parallax once their rotation is taken
    out, and a model whose rotations are 1° a step off disagrees with them; a forward
    flight's pairs show more parallax than translation needs."""
    from quality.consistency import MIN_PAIR_COVERAGE, pair_rotation_fit
    from quality.observability import MIN_DEROTATED_PARALLAX_DEG

    rng = np.random.default_rng(3)
    points = scene(rng)
    n, window = 16, 5  # the keyframes rung's window: 20 15-fps frames, ≈ 4 apart
    pairs = [(i, j) for i in range(n) for j in range(i + 1, min(n, i + window + 1))]
    # hovering: ±0.2 m of sway, turning 0.3° a frame
    sway = rng.uniform(-0.2, 0.2, (n, 3))
    R = rotations_about_y(0.3, n)
    hover = pair_rotation_fit(R, pair_bearings(pairs, *observe(sway, R, points, rng)))
    assert hover["pairs"] == len(pairs) and hover["consecutive"] >= MIN_PAIR_COVERAGE * (n - 1)
    assert hover["median_deg"] < 0.2 and hover["parallax_p90_deg"] < 0.25 * MIN_DEROTATED_PARALLAX_DEG
    # the same pairs against rotations drifting 1° a frame too far
    drifted = pair_rotation_fit(rotations_about_y(1.3, n), pair_bearings(pairs, *observe(sway, R, points, rng)))
    assert drifted["median_deg"] > MAX_ROTATION_DISAGREEMENT_DEG
    # flying forward 3.3 m a frame (10 m/s, keyframes ≈ 4 frames apart): parallax that no
    # rotation explains
    forward = np.c_[np.zeros(n), np.zeros(n), np.arange(n) * 3.3]
    flight = pair_rotation_fit(R, pair_bearings(pairs, *observe(forward, R, points, rng)))
    assert flight["parallax_p90_deg"] > MIN_DEROTATED_PARALLAX_DEG
    print({k: (round(v["median_deg"], 3), round(v["parallax_p90_deg"], 3)) for k, v in (("hover", hover), ("drifted", drifted), ("flight", flight))})


def test_rotation_averaging_recovers_a_turn_and_drops_a_false_pair():
    """``average_rotations`` (a rotation-only model when no mapper starts): pairs of a
    camera turning 0.3° a frame, read with 0.02° of noise, give each frame's rotation back
    to a few hundredths of a degree; one false pair (a look-alike view matched 20° off,
    with 4× the inliers of a true one) is outvoted by the frame's other pairs and dropped
    instead of bending everything after it."""
    from quality.consistency import average_rotations

    rng = np.random.default_rng(5)
    n = 16
    truth = rotations_about_y(0.3, n)
    truth = truth @ truth[0].T  # frame 0 is the world's axes

    def noisy(R, deg):
        return Rotation.from_rotvec(np.radians(deg) * rng.normal(size=3) / np.sqrt(3)).as_matrix() @ R

    turns = {(i, j): (noisy(truth[j] @ truth[i].T, 0.02), 100)
             for i in range(n) for j in range(i + 1, min(n, i + 4))}
    turns[(3, 5)] = (Rotation.from_euler("x", 20, degrees=True).as_matrix() @ turns[(3, 5)][0], 400)

    def errors(rotations):
        return [np.degrees(Rotation.from_matrix(r @ t.T).magnitude()) for r, t in zip(rotations, truth)]

    rotations = average_rotations(turns, n)
    assert max(errors(rotations)) < 0.05, errors(rotations)
    # with every pair trusted the false one bends the frames after it by degrees
    bent = average_rotations(turns, n, max_disagreement_deg=180.0)
    assert max(errors(bent)) > 1.0
    # a frame no pair reaches from an earlier one: no model
    assert average_rotations({k: v for k, v in turns.items() if k[1] != 7}, n) is None
