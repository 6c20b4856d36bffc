"""The quality filter on real drone trajectories (EuRoC, UZH-FPV) and known corruptions."""
import numpy as np
import pytest

from sim.corrupt import inject_jump, inject_noise, real_windows
from quality.calibration import roc_table
from poses.quaternion import normalise
from quality.ukf import score_path
from quality.rules import ScoreParams, evaluate_path
from tests.conftest import shared

HOVER_MPS = 0.25  # below this a 10-s window is hover / take-off, not a camera move


@pytest.fixture(scope="module")
def windows():
    folder = shared("trajectories")
    out = real_windows(folder)
    assert len(out) >= 40
    return out


def fps_speed(centers):
    return float(np.linalg.norm(np.diff(centers, axis=0), axis=1).mean() * 15)


def test_real_windows_pass_the_filter(windows):
    params = ScoreParams()
    kept, hover = [], []
    for name, centers, quats in windows:
        result = evaluate_path(centers, quats, params)
        speed = fps_speed(centers)
        if result["verdict"] == "keep":
            kept.append(result["score"])
            continue
        # the only drops allowed: a window where the drone hovers or takes off, by the
        # speed rules, never by the UKF score
        assert result["rule"] in ("speed burst", "static") and speed < HOVER_MPS, (name, speed, result)
        hover.append(name)
    print(f"{len(kept)} windows kept (max score {max(kept):.3f}), hover windows dropped: {hover}")
    assert len(kept) >= len(windows) - 4
    fpv = [evaluate_path(c, q, params) for n, c, q in windows if "snapdragon" in n]
    assert fpv and all(r["verdict"] == "keep" for r in fpv)  # fast (≈6 m/s) but real


def test_injected_jumps_and_noise_fail_and_the_score_separates(windows):
    params = ScoreParams()
    rng = np.random.default_rng(7)
    clean, corrupted, failed = [], [], 0
    for name, centers, quats in windows:
        if fps_speed(centers) < HOVER_MPS:
            continue
        clean.append(evaluate_path(centers, quats, params)["score"])
        for bad in (inject_jump(centers, rng, size=rng.uniform(0.5, 2.0)),
                    inject_noise(centers, rng, sigma=rng.uniform(0.2, 0.5))):
            result = evaluate_path(bad, quats, params)
            failed += result["verdict"] == "drop"
            corrupted.append(result["score"])
    table = roc_table(np.array(clean + corrupted), np.array([True] * len(clean) + [False] * len(corrupted)))
    print(f"AUC {table['auc']:.4f}: {len(clean)} clean (max {max(clean):.3f}), "
          f"{len(corrupted)} corrupted (min {min(corrupted):.3f}), {failed} dropped")
    assert table["auc"] > 0.99
    assert failed >= 0.95 * len(corrupted)


def test_fast_engine_gives_filterpys_numbers(windows):
    name, centers, quats = windows[10]
    mean = np.linalg.norm(np.diff(centers, axis=0), axis=1).mean()
    path = (centers[:60] - centers[0]) / mean
    fast = score_path(path, quats[:60], engine="fast")
    reference = score_path(path, quats[:60], engine="filterpy")
    np.testing.assert_allclose(fast["distances"], reference["distances"], atol=1e-9)
    assert fast["score"] == pytest.approx(reference["score"], abs=1e-9)


def test_score_ignores_quaternion_sign_scale_and_pose_of_the_world(windows):
    params = ScoreParams()
    name, centers, quats = windows[5]
    base = evaluate_path(centers, quats, params)
    flipped = quats * np.where(np.arange(len(quats)) % 3 == 0, -1.0, 1.0)[:, None]
    assert evaluate_path(centers, flipped, params)["score"] == pytest.approx(base["score"], abs=1e-9)
    # the same path 40× larger, rotated and moved: SfM's gauge freedom changes nothing
    from scipy.spatial.transform import Rotation
    R = Rotation.from_euler("xyz", [20, -50, 110], degrees=True)
    moved = 40 * R.apply(centers) + np.array([5.0, -3.0, 100.0])
    q_moved = normalise(np.array([(R * Rotation.from_quat(q[[1, 2, 3, 0]])).as_quat()[[3, 0, 1, 2]]
                                  for q in quats]))
    assert evaluate_path(moved, q_moved, params)["score"] == pytest.approx(base["score"], rel=1e-3)


def test_rules_fire_in_order_with_their_reasons():
    params = ScoreParams()
    t = np.arange(10) / 15
    line = np.stack([t, 0 * t, 0 * t], 1)
    ident = np.tile([1.0, 0, 0, 0], (10, 1))
    assert evaluate_path(line, ident, params)["rule"] == "too short"
    t = np.arange(40) / 15
    still = np.zeros((40, 3))
    assert evaluate_path(still, np.tile([1.0, 0, 0, 0], (40, 1)), params)["rule"] == "static"
    burst = np.stack([t, 0 * t, 0 * t], 1)
    burst[20:] += 0.5  # one step 8× the others
    result = evaluate_path(burst, np.tile([1.0, 0, 0, 0], (40, 1)), params)
    assert result["rule"] == "speed burst" and "max speed" in result["reason"]
    assert result["score"] is not None  # scored all the same, for calibration
