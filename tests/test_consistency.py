"""quality.consistency: a model's rotations against each neighbouring pair's own geometry."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from quality.consistency import MAX_ROTATION_DISAGREEMENT_DEG, rotation_disagreement

FOCAL_PX = 430.0


def observe(centers, R_wc, points, rng, pixel_noise=0.3):
    """Bearings of every point in front of every camera (keypoint noise in pixels), as
    (bearings, track_point, track_camera)."""
    bearings, track_point, track_camera = [], [], []
    for k, (c, R) in enumerate(zip(centers, R_wc)):
        rays = (points - c) @ R.T  # world → camera k
        front = np.flatnonzero(rays[:, 2] > 1.0)
        xy = rays[front, :2] / rays[front, 2:] + rng.normal(0, pixel_noise / FOCAL_PX, (len(front), 2))
        inside = np.flatnonzero((np.abs(xy[:, 0]) < 0.75) & (np.abs(xy[:, 1]) < 0.42))
        b = np.c_[xy[inside], np.ones(len(inside))]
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
