"""Translation observability: the parallax numbers on known geometry, the rule's two modes,
the stress clips it was calibrated on, and the real sfm stage on a rendered pan and a
rendered forward flight (the pan is flagged, the forward flight is not)."""
from __future__ import annotations

import numpy as np
import pytest

from pipeline.config import build_params
from poses.io import read_trajectory_table, read_tum
from quality.observability import COLUMNS, MEASURES, observability, observable_verdict, triangulation_angles
from quality.rules import RuleParams, apply_rules


def seen_by_all(centers: np.ndarray, points: np.ndarray):
    """Every point observed by every camera: the (point, camera) index of each observation."""
    point, camera = np.meshgrid(np.arange(len(points)), np.arange(len(centers)), indexing="ij")
    return point.ravel(), camera.ravel()


def ground_points(rng, n=1500):
    """Points on rough ground 60–140 m ahead of the cameras (z forward)."""
    return rng.uniform([-60, -30, 60], [60, 30, 140], (n, 3))


# ---------------------------------------------------------------- the pure computation

def test_triangulation_angle_is_the_widest_pair_of_rays():
    centers = np.array([[-1.0, 0, 0], [1.0, 0, 0], [0.0, 0, 0]])
    points = np.array([[0.0, 0, 1.0], [0.0, 0, 5.0]])
    # point 0 seen by all three cameras (widest pair: ±1 m at 1 m depth → 90°); point 1 once
    track_point, track_camera = np.array([0, 0, 0, 1]), np.array([0, 1, 2, 2])
    angles = triangulation_angles(centers, points, track_point, track_camera)
    assert angles[0] == pytest.approx(90.0) and np.isnan(angles[1])
    with pytest.raises(ValueError, match="track_camera indexes a camera outside 0..2"):
        triangulation_angles(centers, points, np.array([0]), np.array([3]))


def random_rotations(rng, n):
    from scipy.spatial.transform import Rotation

    return Rotation.random(n, random_state=int(rng.integers(1 << 31))).as_matrix()


def camera_bearings(centers, R_c2w, points, track_point, track_camera):
    """Unit rays to each observed point in its camera's own frame (what keypoints give)."""
    rays = points[track_point] - centers[track_camera]
    rays = np.einsum("nji,nj->ni", R_c2w[track_camera], rays)  # world → camera: Rᵀ
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def test_pure_rotation_is_unobservable_and_forward_flight_is_observable():
    rng = np.random.default_rng(0)
    points = ground_points(rng)
    # a camera turning on the spot, every frame in another orientation, centres within a
    # millimetre (SfM noise): the de-rotation explains all image motion
    still = rng.normal(0, 1e-3, (40, 3))
    tracks = seen_by_all(still, points)
    turning = observability(still, points, *tracks, camera_bearings(still, random_rotations(rng, 40), points, *tracks))
    assert turning["translation_observable"] is False
    assert turning["derotated_parallax_p90_deg"] < 0.01 and turning["parallax_median_deg"] < 0.01
    assert turning["extent_over_depth"] < 1e-3
    # 25 m straight ahead at ~100 m depth, turning as it goes: parallax no rotation explains
    ahead = np.c_[np.zeros(40), np.zeros(40), np.linspace(0, 25, 40)]
    tracks = seen_by_all(ahead, points)
    forward = observability(ahead, points, *tracks, camera_bearings(ahead, random_rotations(rng, 40), points, *tracks))
    assert forward["translation_observable"] is True
    assert forward["derotated_parallax_p90_deg"] > 5 and forward["parallax_p90_deg"] > 10
    assert forward["baseline_over_depth"] == pytest.approx(25 / forward["median_depth"])
    assert set(COLUMNS) <= set(forward)
    # a sideways slide past a distant flat wall looks like a pan: little de-rotated parallax
    # (the translation is nearly indistinguishable from a turn), though the 3-D angles grow
    wall = np.c_[rng.uniform(-60, 60, (1500, 2)), np.full(1500, 400.0)]
    slide = np.c_[np.linspace(0, 10, 40), np.zeros(40), np.zeros(40)]
    tracks = seen_by_all(slide, wall)
    sliding = observability(slide, wall, *tracks, camera_bearings(slide, np.tile(np.eye(3), (40, 1, 1)), wall, *tracks))
    assert sliding["derotated_parallax_p90_deg"] < 0.5 * sliding["parallax_p90_deg"]


def test_derotated_parallax_takes_a_point_seen_twice_in_one_image_once():
    from quality.observability import derotated_parallax

    rng = np.random.default_rng(1)
    points = ground_points(rng, 40)
    centers = np.array([[0.0, 0, 0], [5.0, 0, 0]])
    point, camera = seen_by_all(centers, points)
    # a merged COLMAP track may hold two observations of one point in the same image
    point, camera = np.r_[point, 7], np.r_[camera, 0]
    rays = points[point] - centers[camera]
    bearings = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    angles = derotated_parallax(bearings, point, camera, len(points))
    assert np.isfinite(angles).all() and angles.max() < 5.0


def test_too_little_to_judge_gives_nan_numbers_and_not_observable():
    result = observability(np.zeros((1, 3)), np.zeros((0, 3)), np.array([], int), np.array([], int))
    assert result["translation_observable"] is False and np.isnan(result["parallax_median_deg"])


# ---------------------------------------------------------------- the rule

def measured_path(**observability_numbers):
    """What ukf-threshold hands the rules for a smooth, well-scored path."""
    return {"frames": 45, "static": False, "max_speed_ratio": 1.2, "score": 0.03, "worst_frame": 3,
            **observability_numbers}


def test_unobservable_rule_drops_or_marks_and_leaves_unmeasured_paths_alone():
    pan = {c: None for c in MEASURES} | {"derotated_parallax_p90_deg": 0.5}
    flight = {c: None for c in MEASURES} | {"derotated_parallax_p90_deg": 6.0}
    dropped = apply_rules(measured_path(**pan), RuleParams())
    assert dropped["verdict"] == "drop" and dropped["rule"] == "unobservable"
    assert "translation unobservable" in dropped["reason"] and dropped["translation_observable"] is False
    marked = apply_rules(measured_path(**pan), RuleParams(unobservable="mark"))
    assert marked["verdict"] == "keep" and marked["translation_observable"] is False
    kept = apply_rules(measured_path(**flight), RuleParams())
    assert kept["verdict"] == "keep" and kept["translation_observable"] is True
    # a model from before the numbers existed: not judged, kept as before
    old = apply_rules(measured_path(), RuleParams())
    assert old["verdict"] == "keep" and old["translation_observable"] is None
    assert observable_verdict({}) is None
    assert observable_verdict({"derotated_parallax_p90_deg": float("nan")}) is False
    # a row keeps NaN as null: other numbers measured (a hover whose frames share too few
    # points for the de-rotated parallax) is unobservable, not unknown
    assert observable_verdict({c: None for c in MEASURES} | {"parallax_median_deg": 1.6}) is False
    assert apply_rules(measured_path(**pan), RuleParams(min_derotated_parallax_deg=0.4))["verdict"] == "keep"
    # the other rules still come first: a bad path is dropped for what is wrong with it
    burst = apply_rules({**measured_path(**pan), "max_speed_ratio": 5.0}, RuleParams(unobservable="mark"))
    assert burst["rule"] == "speed burst"


def test_rule_params_are_validated_like_every_stage_param():
    params = build_params(RuleParams, {"unobservable": "mark", "min_derotated_parallax_deg": 1.5}, "ukf-threshold")
    assert params.unobservable == "mark" and params.min_derotated_parallax_deg == 1.5
    with pytest.raises(ValueError, match="unobservable"):
        build_params(RuleParams, {"unobservable": "ignore"}, "ukf-threshold")
    with pytest.raises(ValueError, match="min_derotated_parallax_deg"):
        build_params(RuleParams, {"min_derotated_parallax_deg": -1.0}, "ukf-threshold")


def test_final_manifest_lists_the_same_observability_columns():
    from dataset.schema import OBSERVABILITY_COLUMNS, TRAJECTORY_COLUMNS

    assert set(OBSERVABILITY_COLUMNS) == set(COLUMNS) and set(COLUMNS) <= set(TRAJECTORY_COLUMNS)


# ---------------------------------------------------------------- stress clips

def test_stress_clip_is_deterministic_and_its_truth_files_round_trip(tmp_path):
    import math

    from poses.quaternion import qlog, qmul, qconj
    from sim.stress import STRESS_KINDS, render_stress_clip, write_truth_table, write_truth_tum

    assert {"pan30", "pan60", "pan120", "orbit", "hover", "forward5", "forward20", "fpv_roll",
            "water", "snow"} <= set(STRESS_KINDS)
    tiny = dict(seconds=1.0, fps=10, size=(48, 80))
    a = render_stress_clip("pan60", tmp_path / "a", seed=3, **tiny)
    b = render_stress_clip("pan60", tmp_path / "b", seed=3, reuse=False, **tiny)
    np.testing.assert_array_equal(a.poses.centers, b.poses.centers)
    np.testing.assert_array_equal(a.poses.quats, b.poses.quats)
    import av
    def frames(p):
        with av.open(str(p)) as c:
            return np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])
    fa, fb = frames(a.video), frames(b.video)
    assert fa.shape == fb.shape == (10, 48, 80, 3)
    # The same pixels up to rare ray ties: one CI run (not reproduced here in 12 renders
    # under load, nor in 2 full suites comparing decoded frames exactly) encoded two renders
    # of this clip to different bytes from the fourth frame on. Exact poses are the
    # guarantee; the pixels must agree to well under a grey level on average (another
    # seed's clip differs by ~46).
    diff = np.abs(fa.astype(int) - fb.astype(int))
    assert diff.mean(axis=(1, 2, 3)).max() < 0.5, diff.mean(axis=(1, 2, 3))
    other_frames = frames(render_stress_clip("pan60", tmp_path / "c", seed=4, **tiny).video)
    assert np.abs(other_frames.astype(int) - fa.astype(int)).mean() > 5
    other = render_stress_clip("pan60", tmp_path / "a", seed=4, **tiny)
    assert not np.allclose(other.poses.centers, a.poses.centers)
    # the motion is what the kind says: 60°/s of yaw, 3 m/s of drift, frame i at i / fps
    assert len(a.poses) == 10 and a.poses.t[3] == pytest.approx(0.3)
    turn = np.degrees(np.linalg.norm(qlog(qmul(a.poses.quats[1:], qconj(a.poses.quats[:-1]))), axis=1))
    assert turn == pytest.approx(np.full(9, 6.0), abs=1e-6)
    speed = np.linalg.norm(np.diff(a.poses.centers, axis=0), axis=1) * 10
    assert speed == pytest.approx(np.full(9, 3.0), abs=1e-6)
    assert a.intrinsics.focal_px == pytest.approx(80 / (2 * math.tan(math.radians(a.intrinsics.hfov_deg) / 2)))
    # truth as TUM text and as the sfm stage's trajectory table
    times, centers, quats = read_tum(write_truth_tum(a, tmp_path / "truth.tum"))
    np.testing.assert_allclose(centers, a.poses.centers, atol=1e-6)
    np.testing.assert_allclose(np.abs((quats * a.poses.quats).sum(1)), 1.0, atol=1e-7)
    table = read_trajectory_table(write_truth_table(a, tmp_path / "truth.parquet"))
    assert len(table["t"]) == 15 and table["has_pose"].all()  # 1 s at 15 fps
    np.testing.assert_allclose(table["centers"], a.poses.centers[np.minimum(np.rint(np.arange(15) / 15 * 10).astype(int), 9)], atol=1e-9)
    with pytest.raises(ValueError, match="unknown stress clip kind 'spin'"):
        render_stress_clip("spin", tmp_path)


# ---------------------------------------------------------------- through real pycolmap

def test_sfm_flags_a_rendered_pan_and_not_a_rendered_forward_flight(tmp_path):
    """The sfm stage (fast preset, real pycolmap) on a 60°/s pan drifting 3 m/s and a
    10 m/s forward flight, 3 s each at 640×360: both register every frame; the pan's
    translation is unobservable (dropped by default, kept and marked with "mark"), the
    forward flight's is observable and matches the ground truth."""
    import pyarrow.parquet as pq

    from pipeline.config import RunConfig
    from pipeline.runner import Pipeline
    from sim.stress import render_stress_clip
    from sim.video import accuracy_against
    from stages import default_stages

    clips = {kind: render_stress_clip(kind, tmp_path / "clips", seconds=3.0, fps=15, size=(360, 640), seed=0)
             for kind in ("pan60", "forward10")}
    quiet = {"progress": False, "log": lambda *a: None}

    def pipeline(**rules):
        config = RunConfig(workdir=str(tmp_path / "w"), sources=[str(c.video) for c in clips.values()], workers=1,
                           stages={"sfm": {"threads": 1}, "ukf-threshold": rules})
        return Pipeline(default_stages(), config)

    pipe = pipeline()
    pipe.run(until="ukf-threshold", **quiet)
    sfm = {r["video_path"]: r for r in pipe.current_view("sfm").to_pylist()}
    pan, forward = (sfm[str(clips[k].video)] for k in ("pan60", "forward10"))
    for row in (pan, forward):
        assert row["status"] == "ok" and row["registered"] == row["reconstructed"], row["error_message"]
    pan_error = accuracy_against(pan["trajectory_path"], clips["pan60"].truth())
    forward_error = accuracy_against(forward["trajectory_path"], clips["forward10"].truth())
    print(f"pan: ATE {pan_error['ate_pct']:.2f} % of the path, de-rotated parallax p90 "
          f"{pan['derotated_parallax_p90_deg']:.2f}°; forward: ATE {forward_error['ate_pct']:.3f} %, "
          f"{forward['derotated_parallax_p90_deg']:.2f}°")
    assert pan["translation_observable"] is False
    assert forward["translation_observable"] is True and forward_error["ate_pct"] < 1.0
    # the consistency checks pass on both sound models (quality.consistency)
    from quality.consistency import MAX_ROTATION_DISAGREEMENT_DEG
    for row in (pan, forward):
        assert row["rotation_disagreement_deg"] < MAX_ROTATION_DISAGREEMENT_DEG and row["observations_per_frame"] >= 30
    verdicts = {r["video_path"]: r for r in pipe.current_view("ukf-threshold").to_pylist()}
    pan_verdict, forward_verdict = (verdicts[str(clips[k].video)] for k in ("pan60", "forward10"))
    assert pan_verdict["status"] == "dropped" and pan_verdict["translation_observable"] is False
    assert forward_verdict["status"] == "ok" and forward_verdict["translation_observable"] is True

    # "mark": the pan reaches the final manifest, marked; only ukf-threshold and normalize run
    marked = pipeline(unobservable="mark")
    ran = {s.name: s.ran for s in marked.run(**quiet)}
    assert ran["sfm"] == ran["ukf-score"] == 0 and ran["ukf-threshold"] == 2
    trajectories = pq.read_table(tmp_path / "w" / "dataset" / "trajectories.parquet").to_pylist()
    by_video = {t["video_id"]: t for t in trajectories}
    if pan_verdict["drop_rule"] == "unobservable":  # (a pan the UKF rules drop stays dropped)
        assert len(trajectories) == 2
        assert by_video[pan["video_id"]]["translation_observable"] is False
    assert by_video[forward["video_id"]]["translation_observable"] is True
    assert by_video[forward["video_id"]]["derotated_parallax_p90_deg"] == pytest.approx(forward["derotated_parallax_p90_deg"])
    assert by_video[forward["video_id"]]["sfm_rung"] == forward["sfm_rung"]  # carried (which rung took it varies by CPU)
