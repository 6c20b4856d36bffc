"""Every 15-fps frame gets a measured pose (issue 21): the ladder's cheap rungs map only
keyframes (or a stride), then localise every other frame in that map (stages.sfm
``localise_frames``). Only a frame that cannot be localised is interpolated, flagged,
counted in ``interpolated_share`` and left out of the motion statistics."""
import json
from fractions import Fraction

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline.config import RunConfig
from pipeline.runner import Pipeline
from poses.quaternion import camera_from_colmap, to_matrix
from stages import default_stages
from stages.sfm import MIN_OBSERVATIONS_PER_FRAME

QUIET = {"progress": False, "log": lambda *a: None}


def step_rotation_errors(trajectory_path, truth) -> np.ndarray:
    """Degrees between the estimated and true rotation of each 15-fps step."""
    table = pq.read_table(trajectory_path).to_pylist()
    frames = {f["frame"]: f for f in truth["frames"]}

    def rotation(qvec, tvec):
        return to_matrix(camera_from_colmap([qvec], [tvec])[1])[0]  # camera→world

    errors = []
    for a, b in zip(table, table[1:]):
        est = [rotation([r["qw"], r["qx"], r["qy"], r["qz"]], [r["tx"], r["ty"], r["tz"]]) for r in (a, b)]
        true = [rotation(frames[r["video_frame"]]["qvec"], frames[r["video_frame"]]["tvec"]) for r in (a, b)]
        delta = (est[0].T @ est[1]).T @ (true[0].T @ true[1])
        errors.append(np.degrees(np.arccos(np.clip((np.trace(delta) - 1) / 2, -1, 1))))
    return np.array(errors)


def interpolation_rotation_errors(truth, every: int) -> np.ndarray:
    """What the 15-fps steps' rotation error would be if only every ``every``-th true pose
    were known and the rest slerped (the keyframe rung before localisation, exact keyframes)."""
    from poses.path import interpolate

    frames = truth["frames"]
    t = np.array([f["t"] for f in frames])
    centers, quats = camera_from_colmap([f["qvec"] for f in frames], [f["tvec"] for f in frames])
    keys = sorted(set(range(0, len(frames), every)) | {len(frames) - 1})
    _, q = interpolate(t[keys], centers[keys], quats[keys], t)
    est, true = to_matrix(q), to_matrix(quats)
    errors = []
    for k in range(len(frames) - 1):
        delta = (est[k].T @ est[k + 1]).T @ (true[k].T @ true[k + 1])
        errors.append(np.degrees(np.arccos(np.clip((np.trace(delta) - 1) / 2, -1, 1))))
    return np.array(errors)


def default_ladder_on(kind: str, tmp_path, until: str):
    """A 3-s rendered stress clip (270×480, 15 fps) through the default ladder up to ``until``."""
    from sim.stress import render_stress_clip

    clip = render_stress_clip(kind, tmp_path / "clips", seconds=3.0, fps=15, size=(270, 480))
    config = RunConfig(workdir=str(tmp_path / "w"), sources=[str(clip.video)], workers=1,
                       stages={"sfm": {"threads": 1}})
    pipe = Pipeline(default_stages(), config)
    pipe.run(until=until, **QUIET)
    return clip, pipe


def test_a_shaken_clip_is_measured_at_every_frame_with_per_step_rotations_right(tmp_path):
    """Gimbal jitter (0.5–2° at 2–8 Hz) on an 8 m/s flight: the default ladder's row
    measures at least 95 % of the 15-fps poses (those between its keyframes nearly all
    localised from the map's points followed by optical flow), and each step's rotation is
    right to a fraction of what interpolating between keyframes would miss."""
    clip, pipe = default_ladder_on("gimbal_jitter", tmp_path, until="sfm")
    [row] = pipe.current_view("sfm").to_pylist()
    assert row["status"] == "ok", (row["error_message"], row["reason"])
    print(row["sfm_rung"], row["mapped"], row["localised"], row["localisation"])
    assert row["frames"] == 45 and row["interpolated_share"] <= 0.05
    assert row["registered"] >= 0.95 * row["frames"] and row["registered_fraction"] == pytest.approx(
        row["registered"] / row["frames"], abs=1e-4)
    if row["mapped"] < row["frames"]:  # a cheap rung: the rest were localised in its map
        assert row["localised"] >= row["registered"] - row["map_registered"] > 0
        # ... nearly all of them from the map's own points followed by optical flow
        assert json.loads(row["localisation"])["tracked"] >= 0.9 * row["localised"], row["localisation"]
    table = pq.read_table(row["trajectory_path"])
    assert sum(table["interpolated"].to_pylist()) == round(row["interpolated_share"] * row["frames"])
    # each measured pose says how: the map's frames, the flow's, SIFT's
    sources = table["pose_source"].to_pylist()
    assert sources.count("map") == row["map_registered"]
    assert sources.count("flow") == json.loads(row["localisation"] or "{}").get("tracked", 0)
    assert sources.count("map") + sources.count("flow") + sources.count("sift") == row["registered"]
    assert all((s is None) == (not r) for s, r in zip(sources, table["registered"].to_pylist()))
    errors = step_rotation_errors(row["trajectory_path"], clip.truth())
    missed = interpolation_rotation_errors(clip.truth(), 8)  # keyframes at most 8 steps apart
    print(f"per-step rotation error: mean {errors.mean():.3f}°, max {errors.max():.3f}°; "
          f"interpolating every 8th true pose: mean {missed.mean():.3f}°")
    assert errors.mean() < 0.2 and errors.max() < 1.0
    assert missed.mean() > 3 * 0.2  # the bound is far below what interpolation would give
    # the localised frames were adjusted with the map (adjust_with_localised)
    attempt = json.loads(row["rung_attempts"])[-1]
    if row["localised"]:
        joint = attempt["joint_adjustment"]
        assert joint["kept"] and joint["frames_added"] >= 0.9 * row["localised"], joint
        assert joint["map_step_turn_deg"] <= 0.5 and joint["observations_added"] >= 30 * joint["frames_added"]
    # its translation is observable, so its path is measured, never held to a line
    refinement = attempt.get("refinement")
    assert row["translation_observable"] and "path prior" not in row["mapper"]
    assert refinement is None or not (refinement["path_prior"] or refinement["held"])


def test_a_pans_path_held_to_a_line_gives_back_its_lens_and_rotations(tmp_path, monkeypatch):
    """A 60°/s pan drifting 3 m/s, 50 m up: its translation is not observable, so the
    mapper's path is noise, and bundle adjustment pays for it with the lens and the
    rotations. The default rung's final robust adjustment holds the centres near the
    constant-velocity line fitted to them (``refine_model(hold_path=True)``): the lens comes
    back to the truth and each 15-fps step's rotation gets closer to it than the same
    rung's with the robust adjustment alone (on this machine: focal 319.4 against 335.5 px,
    true 320; 0.024° against 0.114° a step)."""
    from dataclasses import replace

    from stages import sfm

    rows = {}
    for held in (True, False):
        monkeypatch.setitem(sfm.PRESETS, "keyframes", replace(sfm.PRESETS["keyframes"], path_prior=held))
        clip, pipe = default_ladder_on("pan60", tmp_path / str(held), until="sfm")
        [rows[held]] = pipe.current_view("sfm").to_pylist()
        assert rows[held]["status"] == "ok" and rows[held]["sfm_rung"] == "keyframes", rows[held]["reason"]
        assert rows[held]["translation_observable"] is False and rows[held]["interpolated_share"] <= 0.05
    refinement = {held: json.loads(rows[held]["rung_attempts"])[-1]["refinement"] for held in rows}
    print(refinement, {held: round(rows[held]["focal_px"], 1) for held in rows})
    assert refinement[True]["held"] and refinement[True]["kept"] and rows[True]["mapper"].endswith("(path prior)")
    assert refinement[True]["reproj_px"] <= 1.25 * refinement[True]["reproj_before_px"]
    assert not refinement[False]["held"] and "path prior" not in rows[False]["mapper"]
    true_focal = clip.intrinsics.focal_px
    assert abs(rows[True]["focal_px"] / true_focal - 1) < 0.02
    assert abs(rows[True]["focal_px"] - true_focal) < abs(rows[False]["focal_px"] - true_focal)
    errors = {held: step_rotation_errors(rows[held]["trajectory_path"], clip.truth()) for held in rows}
    print({held: (round(e.mean(), 4), round(e.max(), 4)) for held, e in errors.items()})
    assert errors[True].mean() < 0.6 * errors[False].mean() and errors[True].max() < 0.3


def corrupt(video, out, frames: dict):
    """A copy of ``video`` with the given frames replaced: ``black`` or ``noise``."""
    import av

    rng = np.random.default_rng(0)
    with av.open(str(video)) as src, av.open(str(out), "w") as dst:
        stream = src.streams.video[0]
        enc = dst.add_stream("libx264", rate=Fraction(15, 1))
        enc.width, enc.height, enc.pix_fmt = stream.width, stream.height, "yuv420p"
        enc.options = {"crf": "18", "x264-params": "bframes=0"}
        for i, frame in enumerate(src.decode(stream)):
            image = frame.to_ndarray(format="rgb24")
            if frames.get(i) == "black":
                image = np.zeros_like(image)
            elif frames.get(i) == "noise":
                image = rng.integers(0, 256, image.shape, dtype=np.uint8)
            new = av.VideoFrame.from_ndarray(image, format="rgb24")
            new.pts = i
            for packet in enc.encode(new):
                dst.mux(packet)
        for packet in enc.encode():
            dst.mux(packet)


def test_frames_that_cannot_be_localised_are_interpolated_flagged_and_left_out_of_the_statistics(tmp_path, flight):
    """One black and one noise frame in a rendered flyover: no pose can be measured for
    them, so they are interpolated (a single frame is no gap), flagged in the trajectory
    and in the final frame table, counted in ``interpolated_share`` all the way to the
    final manifest, and the steps touching them are not in stats.json's motion numbers."""
    video, _ = flight
    bad = {12: "black", 30: "noise"}
    corrupted = tmp_path / "corrupted.mp4"
    corrupt(video, corrupted, bad)
    config = RunConfig(workdir=str(tmp_path / "w"), sources=[str(corrupted)], workers=1,
                       # a noise frame reads as a cut to shot-split: here it must stay in the clip;
                       # the UKF threshold is not under test
                       stages={"shot-split": {"threshold": 1000.0}, "sfm": {"threads": 1},
                               "ukf-threshold": {"threshold": 100.0}})
    pipe = Pipeline(default_stages(), config)
    pipe.run(**QUIET)
    [row] = pipe.current_view("sfm").to_pylist()
    assert row["status"] == "ok", (row["error_message"], row["reason"])
    table = pq.read_table(row["trajectory_path"]).to_pylist()
    assert [r["frame"] for r in table if r["interpolated"]] == sorted(bad)
    assert all(r["registered"] for r in table if r["frame"] not in bad)
    assert all(r["pose_source"] is None for r in table if r["frame"] in bad)
    assert all(r["qw"] is not None for r in table) and json.loads(row["frame_gaps"]) == []
    assert row["registered"] == row["frames"] - 2
    assert row["interpolated_share"] == pytest.approx(2 / row["frames"], abs=1e-4)
    failed = json.loads(row["localisation"])["failed"]
    assert {f"{k:05d}.jpg" for k in bad} <= set(failed) or row["mapped"] == row["frames"], failed

    dataset = tmp_path / "w" / "dataset"
    [trajectory] = pq.read_table(dataset / "trajectories.parquet").to_pylist()
    assert trajectory["interpolated_share"] == row["interpolated_share"]
    frames = pq.read_table(dataset / "frames").to_pylist()
    [ukf_row] = pipe.current_view("ukf-score").to_pylist()
    start = ukf_row["segment_start"]  # the trajectory's first frame in the clip's table
    flagged = [f["frame"] for f in frames if f["interpolated"]]
    assert [k + start for k in flagged] == [k for k in sorted(bad) if 0 <= k - start < len(frames)]
    stats = json.loads((dataset / "stats.json").read_text())
    # steps into and out of each flagged frame (the last frame has no step)
    touching = {j for k in flagged for j in (k - 1, k) if 0 <= j < len(frames) - 1}
    assert stats["motion_steps_interpolated"] == len(touching) > 0
    assert stats["motion_steps"] == len(frames) - 1 - len(touching)
    measured = [f["vx"] for i, f in enumerate(frames[:-1]) if i not in touching]
    assert stats["motion_mean"][0] == pytest.approx(np.mean(measured), rel=1e-9, abs=1e-12)

def test_motion_statistics_are_over_measured_steps_only():
    """dataset_statistics on a frame table whose interpolated steps move 100× faster: the
    mean and spread are those of the measured steps."""
    from dataset.export import dataset_statistics
    from dataset.schema import FRAME_SCHEMA, MOTION_COLUMNS

    n = 20
    interpolated = np.zeros(n, bool)
    interpolated[[5, 6, 14]] = True
    touches = interpolated | np.r_[interpolated[1:], False]
    vx = np.where(touches, 100.0, 1.0)
    vx[-1] = np.nan
    columns = {name: pa.nulls(n, FRAME_SCHEMA.field(name).type) for name in FRAME_SCHEMA.names}
    columns.update({"trajectory_id": pa.array(["a"] * n), "frame": pa.array(np.arange(n), pa.int32()),
                    "interpolated": pa.array(interpolated)})
    for c in MOTION_COLUMNS:
        values = vx if c == "vx" else np.where(np.isnan(vx), np.nan, 0.0)
        columns[c] = pa.array(values, pa.float64(), mask=np.isnan(values))
    frames = pa.Table.from_pydict(columns, schema=FRAME_SCHEMA)
    rows = pa.table({"video_id": ["v"], "trajectory_duration_s": [n / 15], "num_images": [4], "fpv": [False],
                     "max_speed_ratio": [1.0], "ukf_score": [0.1]})
    stats = dataset_statistics(rows, [frames])
    assert stats["motion_steps"] == n - 1 - 5 and stats["motion_steps_interpolated"] == 5  # steps 4 5 6 13 14
    assert stats["motion_mean"][0] == pytest.approx(1.0) and stats["motion_std"][0] == pytest.approx(0.0)


def test_a_long_run_without_a_measured_pose_is_a_gap():
    """Every frame is tried: runs of at most MAX_INTERPOLATED_RUN unmeasured frames are
    interpolated (whether they were keyframes or not), longer ones are gaps."""
    from stages.sfm import MAX_INTERPOLATED_RUN, trajectory_table

    records = [{"frame": k, "t": k / 15, "video_frame": k, "name": f"{k:05d}.jpg", "written": k % 4 == 0}
               for k in range(20)]
    missing = {4, 5, 6} | set(range(10, 10 + MAX_INTERPOLATED_RUN + 1))  # 4 is a keyframe
    poses = {f"{k:05d}.jpg": {"qvec": [1, 0, 0, 0], "tvec": [-float(k), 0, 0]} for k in range(20) if k not in missing}
    table, gaps = trajectory_table(records, poses, max_run=MAX_INTERPOLATED_RUN)
    rows = table.to_pylist()
    assert [r["frame"] for r in rows if r["interpolated"]] == [4, 5, 6]
    assert rows[5]["cx"] == pytest.approx(5.0)
    assert gaps == [[10, 10 + MAX_INTERPOLATED_RUN + 1]]
    assert [r["registered"] for r in rows] == [k not in missing for k in range(20)]


def test_a_hover_is_a_rotation_only_row_measured_at_every_frame_and_stops_the_ladder(tmp_path):
    """A rendered hover (±0.2 m at 50 m, the gimbal turning): no rung can triangulate it,
    so until now it climbed all four rungs to a dropped row, 48 % interpolated. Its pairs
    still show how it turned and that there is no parallax (``rotation_only_check``), so
    the first rung that models its rotations (the mapper's, or ``rotation_averaged_model``
    when no mapper starts) holds it: every frame's rotation measured, each step right, the
    translation not measured (centres at the origin, ``translation_observable`` false), and
    ukf-threshold drops it by default."""
    clip, pipe = default_ladder_on("hover", tmp_path, until="ukf-threshold")
    [row] = pipe.current_view("sfm").to_pylist()
    attempts = json.loads(row["rung_attempts"])
    print(row["sfm_rung"], row["mapper"], [(a["rung"], a["outcome"], a["detail"]) for a in attempts], row["localisation"])
    assert row["status"] == "ok", (row["error_message"], row["reason"])
    assert "rotation only" in row["mapper"] and row["observations_per_frame"] < MIN_OBSERVATIONS_PER_FRAME
    assert attempts[-1]["rung"] == row["sfm_rung"] and attempts[-1]["outcome"] == "ok"  # the ladder stopped there
    assert all(a["outcome"] in ("failed", "suspect") for a in attempts[:-1])
    assert row["translation_observable"] is False and row["derotated_parallax_p90_deg"] < 2.4
    assert row["frames"] == 45 and row["interpolated_share"] <= 0.05 and row["registered"] >= 0.95 * row["frames"]
    table = pq.read_table(row["trajectory_path"]).to_pandas()
    measured = table[table["registered"]]
    assert np.allclose(measured[["cx", "cy", "cz"]].to_numpy(), 0.0)  # translation not measured
    errors = step_rotation_errors(row["trajectory_path"], clip.truth())
    true_steps = step_rotation_errors_of_truth(clip.truth())
    print(f"per-step rotation error: mean {errors.mean():.4f}°, max {errors.max():.4f}°; "
          f"true step mean {true_steps.mean():.3f}°")
    assert errors.mean() < 0.3 * true_steps.mean() and errors.max() < 0.5
    [verdict] = pipe.current_view("ukf-threshold").to_pylist()
    assert verdict["status"] == "dropped" and verdict["drop_rule"] == "static"


def step_rotation_errors_of_truth(truth) -> np.ndarray:
    """Degrees each true 15-fps step turns (the scale the errors above are read against)."""
    frames = truth["frames"]
    R = to_matrix(camera_from_colmap([f["qvec"] for f in frames], [f["tvec"] for f in frames])[1])
    return np.array([np.degrees(np.arccos(np.clip((np.trace(a.T @ b) - 1) / 2, -1, 1))) for a, b in zip(R, R[1:])])


def test_the_line_priors_follow_time_and_survive_colmaps_alignment():
    """``path_line_priors`` on a model whose 6 centres wander about a straight
    constant-velocity drift: the priors lie on the line fitted over time (within the
    1e-6 zigzag that keeps COLMAP's Sim(3) alignment from being degenerate), in time
    order whatever the model's image order, with the prior's spread and the path's
    distance from the line said; fewer than 3 frames give no priors."""
    import pycolmap

    from stages.sfm import PATH_PRIOR_STD, path_line_priors

    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera(model="PINHOLE", width=640, height=360, params=[400.0, 400.0, 320.0, 180.0])
    camera.camera_id = 1
    rec.add_camera_with_trivial_rig(camera)
    names = [f"{k:05d}.jpg" for k in range(6)]
    wobble = np.array([0.0, 0.3, -0.2, 0.25, -0.3, 0.0])  # metres across a 1 m/frame drift
    for image_id, k in enumerate([3, 0, 5, 1, 4, 2], start=1):  # not in time order
        centre = np.array([float(k), wobble[k], 10.0])
        image = pycolmap.Image(name=names[k], camera_id=1, image_id=image_id)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(np.eye(3)), -centre))
    images = [image for image in rec.images.values()]
    priors, info = path_line_priors(images, names)
    assert len(priors) == 6 and info["line_length"] == pytest.approx(5.0, abs=0.05)
    assert info["path_off_line"] == pytest.approx(0.3 / 5.0, abs=0.02)
    by_name = {rec.images[p.corr_data_id.id].name: np.asarray(p.position) for p in priors}
    positions = np.array([by_name[n] for n in names])
    steps = np.diff(positions, axis=0)
    assert np.allclose(steps, steps.mean(axis=0), atol=1e-4)  # constant velocity along the line
    assert np.allclose(steps.mean(axis=0), [1.0, 0.0, 0.0], atol=0.05)
    across = positions - positions[0] - np.outer(np.arange(6), steps.mean(axis=0))
    assert 0 < np.abs(across).max() < 1e-4  # the zigzag: off the line, by nothing that matters
    cov = np.asarray(priors[0].position_covariance)
    assert np.allclose(cov, np.eye(3) * (PATH_PRIOR_STD * info["line_length"]) ** 2)
    none, why = path_line_priors(images[:2], names)
    assert none is None and why == {"why": "fewer than 3 frames"}


def test_a_refinement_that_fails_leaves_the_mappers_model_standing(monkeypatch):
    """``keep_refined`` when the adjustment raises (Ceres can fail to factorise a diverged
    problem): the mapper's model and its summary stand, and the record says why."""
    import pycolmap

    from stages import sfm

    def diverged(*args, **kwargs):
        raise RuntimeError("Unable to perform dense Cholesky")

    monkeypatch.setattr(sfm, "refine_model", diverged)
    rec = pycolmap.Reconstruction()
    result = {"mapper": "global", "focal_px": 400.0, "reproj_error": 0.4, "registered": 6,
              "observability": {"translation_observable": False}}
    kept = sfm.keep_refined(rec, result, db=None, window=0, clip_names=None, path_prior=True)
    assert kept is rec and result["mapper"] == "global" and result["focal_px"] == 400.0
    assert result["refinement"]["kept"] is False and result["refinement"]["path_prior"] is True
    assert "RuntimeError: Unable to perform dense Cholesky" in result["refinement"]["why"]


def test_a_path_line_the_adjustment_refuses_falls_back_to_the_plain_one(monkeypatch):
    """``keep_refined`` on a model whose translation is not observable: when the held
    adjustment (centres drawn to a line) is refused, here for a reprojection error 2× the
    mapper's (past ``REFINE_MAX_REPROJ_RATIO``; the temple's ring around an object is no
    line), the plain robust adjustment is tried and kept, the line's attempt stays in the
    record, and the row keeps the mapper's observability verdict."""
    import pycolmap

    from stages import sfm

    held_model, plain_model = pycolmap.Reconstruction(), pycolmap.Reconstruction()

    def refine(rec, clip_names=None, hold_path=False, **kwargs):
        if hold_path:
            return {"model": held_model, "held": True, "line_length": 7.0, "path_off_line": 0.67}
        return {"model": plain_model, "held": False}

    def summary(model, db=None, window=0):
        sound = {"camera_model": "SIMPLE_RADIAL", "camera_params": [400.0, 320.0, 180.0, 0.0],
                 "focal_px": 400.0, "width": 640, "height": 360, "track_length": 5.0,
                 "observations_per_frame": 100.0, "observability": {"translation_observable": True}}
        return {**sound, "reproj_error": 0.8 if model is held_model else 0.38}

    monkeypatch.setattr(sfm, "refine_model", refine)
    monkeypatch.setattr(sfm, "summarise", summary)
    result = {"mapper": "global", "focal_px": 400.0, "reproj_error": 0.4, "registered": 6,
              "observability": {"translation_observable": False}}
    kept = sfm.keep_refined(pycolmap.Reconstruction(), result, db=None, window=0, clip_names=None,
                            path_prior=True)
    assert kept is plain_model and result["mapper"] == "global (refined)"
    refused = result["refinement"]["path_prior_refused"]
    assert refused["held"] and refused["kept"] is False and refused["reproj_px"] == 0.8
    assert result["refinement"]["kept"] and not result["refinement"]["held"]
    assert result["observability"] == {"translation_observable": False}  # the mapper's verdict


def test_step_turn_is_how_far_each_frame_to_frame_rotation_moved():
    """``step_turn`` (the held-line guard's measure): two models of 5 frames in time order,
    the second with frame 2 turned 2° about its optical axis: the two steps into and out of
    it moved 2°, the other two not at all, so the median step moved 1°; a model against
    itself, 0°; and a common turn of every camera (a new world frame) moves no step."""
    import pycolmap

    from stages.sfm import step_turn

    def model(turn_deg: float, common_deg: float = 0.0):
        rec = pycolmap.Reconstruction()
        camera = pycolmap.Camera(model="PINHOLE", width=640, height=360, params=[400.0, 400.0, 320.0, 180.0])
        camera.camera_id = 1
        rec.add_camera_with_trivial_rig(camera)
        for k in range(5):
            yaw = np.radians(3.0 * k + common_deg)  # a pan, 3° a frame
            roll = np.radians(turn_deg if k == 2 else 0.0)
            R = (np.array([[np.cos(roll), -np.sin(roll), 0], [np.sin(roll), np.cos(roll), 0], [0, 0, 1]])
                 @ np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]]))
            image = pycolmap.Image(name=f"{k:05d}.jpg", camera_id=1, image_id=k + 1)
            rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(R), np.zeros(3)))
        return rec

    names = [f"{k:05d}.jpg" for k in range(5)]
    assert step_turn(model(0.0), model(0.0), names) == pytest.approx(0.0, abs=1e-6)
    assert step_turn(model(0.0), model(2.0), names) == pytest.approx(1.0, abs=1e-3)
    assert step_turn(model(0.0), model(0.0, common_deg=20.0), names) == pytest.approx(0.0, abs=1e-6)


def test_a_localised_frame_adjusted_with_its_map_comes_to_its_true_pose(monkeypatch):
    """``adjust_with_localised`` on a forward flight's map (6 frames, 300 points seen with
    0.3 px of noise) and two frames localised in it: one starting 0.3° off its true
    rotation, whose 300 inliers are the true points' projections (0.3 px of noise), and one
    with 20 inliers (below ``JOINT_MIN_OBSERVATIONS``). The first joins the adjustment and
    comes back to within 0.05° of its true rotation, its centre to within 1 cm; the second
    is left as it was; the map frames' steps turn by no more than their noise allows
    (< 0.05°); ``result``'s map poses are the joint model's; the record says what was
    added. When the adjustment raises (Ceres failing to factorise), ``result`` is left as
    it was and the record says why."""
    import pycolmap

    from poses.quaternion import from_matrix
    from stages.sfm import JOINT_MIN_OBSERVATIONS, adjust_with_localised

    rng = np.random.default_rng(0)
    f, w, h = 400.0, 640, 360
    points = np.column_stack([rng.uniform(-8, 8, 300), rng.uniform(-4, 4, 300), rng.uniform(10, 30, 300)])

    def turn(deg):  # about the vertical axis
        a = np.radians(deg)
        return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])

    def project(R, t, xyz, noise):
        cam = xyz @ R.T + t
        return f * cam[:, :2] / cam[:, 2:] + [w / 2, h / 2] + rng.normal(0, noise, (len(xyz), 2))

    true = {f"{k:05d}": (turn(0.5 * k), -turn(0.5 * k) @ np.array([0.0, 0.0, 0.4 * k])) for k in range(8)}
    mapped, localised = ["00000", "00002", "00003", "00004", "00006", "00007"], ["00001", "00005"]
    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera(model="SIMPLE_RADIAL", width=w, height=h, params=[f, w / 2, h / 2, 0.0])
    camera.camera_id = 1
    rec.add_camera_with_trivial_rig(camera)
    for image_id, name in enumerate(mapped, start=1):
        R, t = true[name]
        image = pycolmap.Image(name=name, keypoints=project(R, t, points, 0.3), camera_id=1, image_id=image_id)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(R), t))
    point_ids = []
    for j, xyz in enumerate(points):
        track = pycolmap.Track()
        for image_id in range(1, len(mapped) + 1):
            track.add_element(image_id, j)
        point_ids.append(rec.add_point3D(xyz, track))
    point_ids = np.array(point_ids)
    rec.update_point_3d_errors()

    def pose(R, t):
        return {"qvec": [float(v) for v in from_matrix(R[None])[0]], "tvec": [float(v) for v in t]}

    R1, t1 = true["00001"]
    R5, t5 = true["00005"]
    result = {"mapper": "global (refined)", "reproj_error": float(rec.compute_mean_reprojection_error()),
              "poses": {name: pose(*true[name]) for name in mapped},
              "localised": {"00001": pose(turn(0.3) @ R1, t1), "00005": pose(R5, t5)}}
    few = JOINT_MIN_OBSERVATIONS - 10
    correspondences = {"00001": (project(R1, t1, points, 0.3), point_ids),
                       "00005": (project(R5, t5, points[:few], 0.3), point_ids[:few])}
    before_5 = dict(result["localised"]["00005"])
    joint, record = adjust_with_localised(rec, result, correspondences, sorted(true))
    assert joint is not None and record["kept"], record
    assert record["frames_added"] == 1 and record["observations_added"] == len(points)
    assert record["map_step_turn_deg"] < 0.05 and record["reproj_px"] < 1.25 * result["reproj_error"]
    q = result["localised"]["00001"]["qvec"]
    R = to_matrix(np.array([q]))[0]  # world→camera, as COLMAP's
    off = np.degrees(np.arccos(np.clip((np.trace(R @ R1.T) - 1) / 2, -1, 1)))
    print(f"localised frame: {off:.4f}° off its true rotation after, 0.3° before; map steps turned "
          f"{record['map_step_turn_deg']:.4f}°")
    assert off < 0.05, off
    centre = -R.T @ np.array(result["localised"]["00001"]["tvec"])
    assert np.linalg.norm(centre - (-R1.T @ t1)) < 0.01
    assert result["localised"]["00005"] == before_5
    by_name = {image.name: image for image in joint.images.values()}
    assert set(by_name) == set(mapped) | {"00001"}
    for name in mapped:
        assert np.allclose(result["poses"][name]["tvec"], by_name[name].cam_from_world().translation)

    def diverged(*args, **kwargs):
        raise RuntimeError("Unable to perform dense Cholesky")

    monkeypatch.setattr(pycolmap, "bundle_adjustment", diverged)
    untouched = json.loads(json.dumps(result))
    joint, record = adjust_with_localised(rec, result, correspondences, sorted(true))
    assert joint is None and record["kept"] is False and "Unable to perform dense Cholesky" in record["why"]
    assert result == untouched


def drifting_plane(folder, black=(), wrong=0):
    """Six frames (640×360, PNG) of a textured plane 10 m ahead, fronto-parallel, seen by a
    camera (focal 400 px) sliding so that the image drifts 2.5 px right and 0.75 px down a
    frame: each frame is the texture shifted exactly so (cubic interpolation). Map frames 0
    and 5 in a pycolmap model with 300 keypoints each on the plane's 3-D points and their
    true poses; the frames in ``black`` are black; the first ``wrong`` points' keypoints in
    frame 5 are 4 px off. Returns (names, model, the keypoints of frame 0, drift, point
    ids, the true camera centres)."""
    import cv2
    import pycolmap

    rng = np.random.default_rng(0)
    h, w, f, depth, drift = 360, 640, 400.0, 10.0, np.array([2.5, 0.75])
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (h + 80, w + 80)).astype(np.float32), (0, 0), 2.0)
    texture = cv2.normalize(texture, None, 0, 255, cv2.NORM_MINMAX)
    names = [f"{k:05d}.png" for k in range(6)]
    centres = [np.array([-depth * dx / f, -depth * dy / f, 0.0]) for dx, dy in (drift * k for k in range(6))]
    for k, name in enumerate(names):
        dx, dy = drift * k
        shift = np.float32([[1, 0, dx - 40], [0, 1, dy - 40]])  # content moves by (dx, dy)
        frame = np.clip(cv2.warpAffine(texture, shift, (w, h), flags=cv2.INTER_CUBIC), 0, 255).astype(np.uint8)
        cv2.imwrite(str(folder / name), np.zeros_like(frame) if k in black else frame)
    seeds = np.column_stack([rng.uniform(40, w - 60, 300), rng.uniform(40, h - 40, 300)])
    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera(model="SIMPLE_RADIAL", width=w, height=h, params=[f, w / 2, h / 2, 0.0])
    camera.camera_id = 1
    rec.add_camera_with_trivial_rig(camera)
    for image_id, k in ((1, 0), (2, 5)):
        keypoints = seeds + drift * k
        keypoints[:wrong] += [4.0, 0.0] if k == 5 else [0.0, 0.0]
        image = pycolmap.Image(name=names[k], keypoints=keypoints, camera_id=1, image_id=image_id)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(), -centres[k]))
    point_ids = []
    for j, (u, v) in enumerate(seeds):
        track = pycolmap.Track()
        track.add_element(1, j)
        track.add_element(2, j)
        xyz = [(u - w / 2) * depth / f, (v - h / 2) * depth / f, depth]  # seen from frame 0's centre, the origin
        point_ids.append(rec.add_point3D(np.array(xyz), track))
    return names, rec, seeds, drift, point_ids, centres


def test_map_points_are_followed_into_the_frames_between_by_optical_flow(tmp_path):
    """``tracked_into_frames`` on ``drifting_plane`` with frame 2 black and 20 points 4 px
    off in map frame 5: the map's keypoints are followed into frames 1, 3 and 4 to a
    fraction of a pixel of where they truly are (on this machine 0.02–0.06 px median;
    frames 1 and 3 by chains that step over the black frame); the black frame gets no
    matches; and the 20 wrong points reach every frame from both chains disagreeing, so
    they are dropped."""
    from stages.sfm import LOCALISE_MIN_INLIERS, tracked_into_frames

    names, rec, seeds, drift, point_ids, _ = drifting_plane(tmp_path, black=(2,), wrong=20)
    index = {pid: j for j, pid in enumerate(point_ids)}
    tracked = tracked_into_frames(tmp_path, rec, names)
    assert set(tracked) <= {names[1], names[3], names[4]} and names[2] not in tracked
    bad = set(point_ids[:20])
    for k in (1, 3, 4):
        xy, ids = tracked[names[k]]
        right = np.array([pid not in bad for pid in ids])
        truth = seeds[[index[pid] for pid in ids]] + drift * k
        error = np.linalg.norm(xy - truth, axis=1)[right]
        print(f"frame {k}: {len(ids)} points, {np.sum(~right)} of the wrong ones; "
              f"error median {np.median(error):.3f} px, max {error.max():.3f} px")
        assert len(ids) >= LOCALISE_MIN_INLIERS and right.sum() >= 0.9 * (len(seeds) - len(bad))
        assert np.median(error) < 0.1 and error.max() < 0.25
        assert len(set(ids.tolist())) == len(ids)  # each point once
        assert not set(ids.tolist()) & bad  # both chains reach it: the wrong points disagree by 4 px


def test_frames_followed_by_optical_flow_are_localised_at_their_true_poses(tmp_path):
    """``localise_frames`` on ``drifting_plane`` (no black frame): the four frames between
    the two map frames are all localised from the flow (``tracked`` 4, source ``flow``, no
    SIFT extraction: no database is opened), each centre within 3 mm of the truth (the
    camera slides 6 cm a frame) and its rotation within 0.02°, and each frame's inliers are
    handed on for the joint adjustment: pixels and ids of points the map has, each once."""
    from stages.sfm import localise_frames

    names, rec, _, _, _, centres = drifting_plane(tmp_path)
    correspondences: dict = {}
    poses, summary = localise_frames(tmp_path / "no.db", tmp_path, tmp_path / "work", rec, None, names,
                                     correspondences=correspondences)
    assert summary["tracked"] == summary["localised"] == summary["tried"] == 4, summary
    assert not (tmp_path / "no.db").exists() and summary["failed"] == {}
    for k in range(1, 5):
        pose = poses[names[k]]
        assert pose["source"] == "flow" and pose["inliers"] >= 0.9 * 300
        R = to_matrix(np.array([pose["qvec"]]))[0]  # world→camera
        centre = -R.T @ np.array(pose["tvec"])
        turned = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
        print(f"frame {k}: centre {1000 * np.linalg.norm(centre - centres[k]):.2f} mm off, turned {turned:.4f}°")
        assert np.linalg.norm(centre - centres[k]) < 0.003 and turned < 0.02
        xy, ids = correspondences[names[k]]
        assert len(xy) == len(ids) == pose["inliers"] == len(set(ids.tolist()))
        assert all(rec.exists_point3D(int(pid)) for pid in ids)


def test_the_flow_is_for_frames_whose_viewpoint_barely_changes(tmp_path):
    """``view_change_per_frame`` on ``drifting_plane``: the camera slides 6.5 cm a frame
    (frames 0 and 5 of the map are 33 cm apart) with the points 10–13 m away, about 0.006
    of the depth a frame, well under ``FLOW_MAX_VIEW_CHANGE`` (the rendered video clips
    measured 0.002–0.012); with the centres 20 times further apart, 20 times that, over it
    (the temple's still images: 0.13); and NaN for a map without points."""
    import pycolmap

    from stages.sfm import FLOW_MAX_VIEW_CHANGE, view_change_per_frame

    names, rec, _, drift, _, centres = drifting_plane(tmp_path)
    change = view_change_per_frame(rec, names)
    depths = [np.linalg.norm(p.xyz - centre) for p in rec.points3D.values() for centre in (centres[0], centres[5])]
    expected = np.linalg.norm(centres[5] - centres[0]) / 5 / np.median(depths)
    print(f"view change {change:.5f} of the depth a frame (expected {expected:.5f})")
    assert change == pytest.approx(expected, rel=0.02) and change < FLOW_MAX_VIEW_CHANGE / 5
    for image in rec.images.values():
        if image.name == names[5]:
            rec.frames[image.frame_id].rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(), -20 * centres[5])
    far = view_change_per_frame(rec, names)
    assert far == pytest.approx(20 * expected, rel=0.1) and far > FLOW_MAX_VIEW_CHANGE
    for point_id in list(rec.point3D_ids()):
        rec.delete_point3D(point_id)
    assert np.isnan(view_change_per_frame(rec, names))


def arc_of_views(step_m, views=12, noise_px=0.3, seed=0):
    """A model of ``views`` cameras on an arc 10 m around 600 points in a 6-m box, each
    ``step_m`` from the last along it and alternately ``step_m`` above and below its plane
    (views turning about one axis only cannot tell the principal point across that axis
    from a turn), turned to look at the box, seen by a 936×624 camera whose principal point
    is 4.5 px left of and 5 px above the image's centre (as the Strecha sets' lens at this
    size), with ``noise_px`` of noise; the model (true poses and points) has its camera's
    at the centre. Returns (model, names, true principal point)."""
    import pycolmap

    rng = np.random.default_rng(seed)
    f, w, h, radius = 800.0, 936, 624, 10.0
    true_point = np.array([w / 2 - 4.5, h / 2 - 5.0])
    points = rng.uniform(-3, 3, (600, 3))
    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera(model="SIMPLE_RADIAL", width=w, height=h, params=[f, w / 2, h / 2, 0.0])
    camera.camera_id = 1
    rec.add_camera_with_trivial_rig(camera)
    names, seen = [f"{k:05d}.png" for k in range(views)], []
    for k, name in enumerate(names):
        a = (k - (views - 1) / 2) * step_m / radius
        centre = radius * np.array([np.sin(a), 0.0, -np.cos(a)]) + [0.0, step_m * (-1) ** k, 0.0]
        forward = -centre / np.linalg.norm(centre)
        right = np.cross([0.0, 1.0, 0.0], forward)
        right /= np.linalg.norm(right)
        R = np.stack([right, np.cross(forward, right), forward])  # world→camera
        cam = (points - centre) @ R.T
        xy = f * cam[:, :2] / cam[:, 2:] + true_point + rng.normal(0, noise_px, (len(points), 2))
        seen.append(((xy >= 0) & (xy < [w, h])).all(axis=1))
        image = pycolmap.Image(name=name, keypoints=xy, camera_id=1, image_id=k + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ centre))
    for j, xyz in enumerate(points):
        track = pycolmap.Track()
        for k in range(views):
            if seen[k][j]:
                track.add_element(k + 1, j)
        if track.length() >= 2:
            rec.add_point3D(xyz, track)
    rec.update_point_3d_errors()
    return rec, names, true_point


def _mapped_and_refined(step_m, seed=0):
    """``arc_of_views`` adjusted once with the principal point held at the centre (as a
    mapper leaves it), then through ``keep_refined``: (its model, the result, the true
    model, the true principal point, the held model). Adjustments copy: ``rec`` stays true."""
    from stages import sfm

    rec, names, true_point = arc_of_views(step_m, seed=seed)
    mapped = sfm.refine_model(rec, names)["model"]
    result = {**sfm.summarise(mapped), "mapper": "global", "suspect_reasons": [],
              "observability": {"translation_observable": True}}
    model = sfm.keep_refined(mapped, result, db=None, window=0, clip_names=names, path_prior=False)
    return model, result, rec, true_point, mapped


def test_the_principal_point_is_adjusted_in_a_map_of_still_photographs_and_held_in_videos():
    """``keep_refined`` on ``arc_of_views``: with 1 m between views (still photographs: the
    camera moves about 0.2 of the scene's depth a view, above
    ``PRINCIPAL_POINT_MIN_VIEW_CHANGE``) the principal point is adjusted and found within
    2.5 px of the truth (the centre is 5 px off), and the view-to-view rotations come out
    under half as far from the truth (``step_turn``: the median step) as with it held at
    the centre (seeds 0–7 of this scene, on this machine: 0.3–1.6 px, 0.08–0.17×; seed 0
    here); with 0.15 m between views (0.03: a video's rate) it is held at the centre."""
    from stages import sfm

    model, result, truth, true_point, held = _mapped_and_refined(1.0)
    names = sorted(image.name for image in truth.images.values())
    record = result["refinement"]
    assert record["kept"] and record["principal_point_freed"], record
    assert 0.15 < record["view_change_per_frame"] < 0.3
    point = np.array(record["principal_point_px"])
    freed_error, held_error = sfm.step_turn(truth, model, names), sfm.step_turn(truth, held, names)
    print(f"still photographs: principal point {point} (true {true_point}); rotation a step "
          f"{freed_error:.4f}° freed, {held_error:.4f}° held")
    assert np.abs(point - true_point).max() < 2.5
    assert freed_error < 0.5 * held_error

    model, result, *_ = _mapped_and_refined(0.15)
    assert result["refinement"]["kept"] and not result["refinement"]["principal_point_freed"]
    assert 0.02 < result["refinement"]["view_change_per_frame"] < 0.05
    camera = sfm.model_camera(model)
    assert [camera.params[k] for k in camera.principal_point_idxs()] == [936 / 2, 624 / 2]


def test_a_principal_point_adjusted_too_far_off_centre_is_refused_and_the_map_refined_with_it_held(monkeypatch):
    """A refinement whose principal point lands more than ``MAX_PRINCIPAL_POINT_OFFSET`` off
    the centre is suspect: with the bound made 0.1 % (the arc's true point is 0.5 % / 0.8 %
    off) the freed attempt on ``arc_of_views`` is refused and kept in the record with why,
    and the map is refined again with the principal point held, and kept. The check itself:
    6 % off is suspect, the centre is not."""
    from stages import sfm

    monkeypatch.setattr(sfm, "MAX_PRINCIPAL_POINT_OFFSET", 0.001)
    model, result, *_ = _mapped_and_refined(1.0)
    record = result["refinement"]
    refused = record["principal_point_refused"]
    assert refused["principal_point_freed"] and not refused["kept"] and "principal point" in refused["why"]
    assert record["kept"] and not record["principal_point_freed"] and result["mapper"] == "global (refined)"
    camera = sfm.model_camera(model)
    assert [camera.params[k] for k in camera.principal_point_idxs()] == [936 / 2, 624 / 2]

    monkeypatch.undo()
    summary = {"camera_model": "SIMPLE_RADIAL", "camera_params": [800.0, 936 * 0.56, 312.0, 0.0],
               "principal_point": [936 * 0.56, 312.0], "width": 936, "height": 624, "focal_px": 800.0,
               "reproj_error": 0.3, "track_length": 5.0}
    assert sfm.principal_point_offset(summary) == pytest.approx(0.06)
    assert any(r.startswith("principal point") for r in sfm.suspect_reasons(summary))
    assert not any(r.startswith("principal point")
                   for r in sfm.suspect_reasons({**summary, "principal_point": [468.0, 312.0]}))
