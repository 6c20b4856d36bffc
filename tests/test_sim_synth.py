"""The synthetic training set (sim/synth.py, ``pipeline synth``): the final manifest's
schema, ground-truth poses that the stored motions integrate back to, images on disk."""
from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest

from dataset.schema import DEPTH_COLUMNS, FRAME_SCHEMA, MOTION_COLUMNS
from poses.path import integrate
from sim.env import load_world
from sim.scenes import SceneConfig, SceneId, split_of
from sim.synth import FLIGHT_TYPES, SynthConfig, draw_flight, flight_is_valid, scene_plan

SMALL = SceneConfig(size_m=160.0, cell_m=4.0)


def test_pipeline_synth_writes_a_final_manifest_that_integrates_back(tmp_path):
    from app.cli import main

    work = tmp_path / "w"
    assert main(["synth", "--flights", "4", "--workdir", str(work), "--seconds", "3", "--per-scene", "2",
                 "--scene-size", "160", "--jobs", "1", "--no-progress"]) == 0
    dataset = work / "dataset"
    trajectories = pq.read_table(dataset / "trajectories.parquet").to_pylist()
    frames = pq.read_table(dataset / "frames")
    assert len(trajectories) == 4 and frames.num_rows == 4 * 45
    assert frames.schema.names == FRAME_SCHEMA.names + list(DEPTH_COLUMNS)  # + the renderer's depth per image
    assert {t["source"] for t in trajectories} == {"synthetic"}
    assert all(t["preset"].split(":")[1] in FLIGHT_TYPES for t in trajectories)
    assert all(split_of(int(t["video_id"].rsplit("-", 1)[1])) == "train" for t in trajectories)
    import cv2

    for t in trajectories:
        rows = frames.filter(frames["trajectory_id"].to_numpy(zero_copy_only=False) == t["trajectory_id"]).sort_by("frame")
        pos = np.stack([rows[c].to_numpy() for c in "xyz"], 1)
        quat = np.stack([rows[c].to_numpy() for c in ("qw", "qx", "qy", "qz")], 1)
        motion = np.stack([rows[c].to_numpy(zero_copy_only=False).astype(float) for c in MOTION_COLUMNS], 1)
        assert np.isnan(motion[-1]).all() and not np.isnan(motion[:-1]).any()
        assert np.allclose(pos[0], 0) and np.allclose(quat[0], [1, 0, 0, 0])
        # the stored motions drive the stored poses (poses.path.integrate inverts motions)
        p, q = integrate(pos[0], quat[0], motion[:-1, :3], motion[:-1, 3:])
        assert np.allclose(p, pos, atol=1e-8)
        assert np.allclose(np.abs((q * quat).sum(1)), 1.0, atol=1e-10)
        # normalised: mean speed one unit per 15-fps frame
        assert np.linalg.norm(np.diff(pos, axis=0), axis=1).mean() == pytest.approx(1.0, rel=1e-9)
        images = [p for p in rows["image_path"].to_pylist() if p]
        assert len(images) == t["num_images"] == 9
        for rel in images:
            assert rel.startswith("images/") and (work / "media" / rel).is_file()
            image = cv2.imread(str(dataset / rel))
            assert image.shape == (168, 294, 3)
        assert rows["image_index"].to_pylist()[::5] == list(range(9))
    # synth_report.json: each flight's manoeuvres, its smallest clearance, its metres per unit
    import json

    report = json.loads((work / "synth_report.json").read_text())
    assert len(report["flights"]) == 4 and {f["trajectory_id"] for f in report["flights"]} == \
        {t["trajectory_id"] for t in trajectories}
    assert all(f["min_clearance_m"] >= 1.0 - 1e-3 for f in report["flights"])  # none touches anything
    assert all(0.5 <= f["unit_ratio"] <= 1.5 for f in report["flights"])
    summary = report["summary"]
    assert 0.0 <= summary["avoidance_share"] <= 1.0 and summary["unit_within_50pct_share"] == 1.0
    assert summary["min_clearance_m"] == min(f["min_clearance_m"] for f in report["flights"])
    events = [e for f in report["flights"] for e in f["manoeuvres"]]
    assert sum(summary["manoeuvres_by_obstacle"].values()) == len(events)
    assert all(e["kind"] in ("turn", "climb", "turn+climb", "slow") and "blocked_by" in e for e in events)
    version = (dataset / "VERSION").read_text()
    assert main(["synth", "--flights", "4", "--workdir", str(work), "--seconds", "3", "--per-scene", "2",
                 "--scene-size", "160", "--jobs", "1", "--no-progress"]) == 0
    assert (dataset / "VERSION").read_text() == version  # same arguments: the same export


def test_every_flight_type_flies_clear_of_the_scene():
    config = SynthConfig(seconds=3.0, scene=SMALL, tries=60)
    for scene in (SceneId("forest", 5), SceneId("city", 10)):
        world = load_world(scene, SMALL, config.shading, config.clearance_m)
        for kind in FLIGHT_TYPES:
            rng = np.random.default_rng([1, FLIGHT_TYPES.index(kind)])
            flight = draw_flight(world, rng, SynthConfig(seconds=3.0, scene=SMALL, types=(kind,), tries=60), kind)
            assert flight.kind == kind and flight.fpv == (kind == "fpv_dive")
            assert flight_is_valid(world, flight, config) is None
            assert len(flight.centers) == 45


def test_synthetic_scenes_come_from_the_training_split_only():
    plan = scene_plan(SynthConfig(flights=95, flights_per_scene=10, seed=3))
    assert len(plan) == 10 and sum(len(i) for _, i in plan) == 95
    assert {s.split for s, _ in plan} == {"train"}
    assert plan == scene_plan(SynthConfig(flights=95, flights_per_scene=10, seed=3))


@pytest.mark.slow  # 58–140 s on this busy 2-core machine: rendering and SfM of two clips
def test_pipeline_synth_via_pipeline_sends_rendered_videos_through_every_stage(tmp_path):
    """2 flights of 4 s rendered as 216×384 30-fps mp4s, then scrape → … → normalize on
    them: every flight accounted for, the dataset marked synthetic-sfm, and the SfM paths
    within 1 % of the ground truth that rendered them."""
    import glob
    import json

    from app.cli import main
    from poses.io import read_tum
    from poses.video import probe_video

    work = tmp_path / "w"
    flights = ["--flights", "2", "--seconds", "4", "--per-scene", "1", "--scene-size", "240",
               "--types", "flyover,orbit", "--jobs", "2", "--no-progress"]
    args = ["synth", "--via-pipeline", "--workdir", str(work), "--video-size", "216x384", "--set", "sfm.preset=fast",
            *flights]
    assert main(args) == 0
    report = json.loads((work / "synth_report.json").read_text())
    assert report["source"] == "synthetic-sfm" and report["stages"] == {"sfm": {"preset": "fast"}}
    records = report["flights"]
    assert len(records) == 2 and {r["type"] for r in records} <= {"flyover", "orbit"}
    for r in records:
        info = probe_video(str(work / r["video"]))
        assert (info.width, info.height, info.fps) == (384, 216, 30.0)
        truth = json.loads((work / r["truth"]).read_text())
        assert len(truth["frames"]) == 119  # 4 s planned at 15 fps (60 poses), interpolated to 30 fps
        # every flight is in the dataset, or each of its clips says where and why it stopped
        assert r["status"] == "ok" or (r["clips"] and all(c["why"] for c in r["clips"]))
        for clip in r["clips"]:
            if "sfm_ate_pct" in clip:  # SfM noise, but a sound reconstruction
                assert clip["sfm_ate_pct"] < 1.0 and clip["sfm_rot_err_deg"] < 1.0
    in_dataset = [c for r in records for c in r["clips"] if c.get("trajectory_id")]
    assert in_dataset, "no flight reached the dataset"
    dataset = work / "dataset"
    trajectories = pq.read_table(dataset / "trajectories.parquet").to_pylist()
    assert sorted(t["trajectory_id"] for t in trajectories) == sorted(c["trajectory_id"] for c in in_dataset)
    assert {t["source"] for t in trajectories} == {"synthetic-sfm"}
    assert {t["preset"] for t in trajectories} == {"fast"} and all(t["ukf_score"] is not None for t in trajectories)
    frames = pq.read_table(dataset / "frames")
    assert frames.schema.names == FRAME_SCHEMA.names
    assert all((dataset / p).is_file() for p in frames["image_path"].to_pylist() if p)
    for clip in in_dataset:
        # the dataset's path and the truth normalised the same way (first frame at the
        # origin, mean speed 1), compared with no alignment at all: the pipeline's axes,
        # scale and time stamps agree with the renderer's
        t, centers, quats = read_tum(dataset / "tum" / f"{clip['trajectory_id']}.txt")
        t_true, c_true, q_true = read_tum(work / "synth_truth" / "tum" / f"{clip['trajectory_id']}.txt")
        assert np.array_equal(t, t_true) and len(t) == 60
        assert np.linalg.norm(centers - c_true, axis=1).max() < 0.02 * (len(t) - 1)
        assert np.degrees(2 * np.arccos(np.clip(np.abs((quats * q_true).sum(1)), 0, 1))).max() < 2.0
        assert clip["dataset_ate_pct"] < 1.0
    # the same flights as plain `pipeline synth` draws for these arguments
    assert main(["synth", "--workdir", str(tmp_path / "direct"), *flights]) == 0
    direct = {json.loads(open(f).read())["spec"]["index"]: json.loads(open(f).read())["centers_m"]
              for f in glob.glob(str(tmp_path / "direct" / "media" / "synth" / "*" / "*" / "flight.json"))}
    for r in records:
        truth = json.loads((work / r["truth"]).read_text())
        assert np.allclose([f["center"] for f in truth["frames"][::2]], direct[r["index"]], atol=1e-5)
    # a rerun renders nothing, runs nothing and exports the same dataset
    version, mtimes = (dataset / "VERSION").read_text(), [(work / r["video"]).stat().st_mtime_ns for r in records]
    assert main(args) == 0
    assert (dataset / "VERSION").read_text() == version
    assert [(work / r["video"]).stat().st_mtime_ns for r in records] == mtimes


def test_kill_9_of_pipeline_synth_leaves_no_scene_worker(tmp_path):
    """`pipeline synth --jobs 2` renders scenes in joblib (loky) workers; the CLI starts
    them watching the command (``pipeline.worker.joblib_workers_follow_this_process``), so
    a kill -9 of the command mid-scene leaves none of them rendering on."""
    import os
    import signal
    import subprocess
    import sys
    import time
    import uuid
    from pathlib import Path

    from tests.test_resume import assert_gone, survivors

    root = Path(__file__).resolve().parents[1]
    marker = uuid.uuid4().hex
    env = {**os.environ, "PYTHONPATH": str(root), "DRONEMOTION_TEST_RUN": marker}
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "synth", "--flights", "40", "--per-scene", "1",
                             "--seconds", "10", "--jobs", "2", "--no-progress", "--workdir", str(tmp_path / "w")],
                            env=env, cwd=root, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    # the command, its two scene workers (and loky's resource tracker) all carry the marker
    while proc.poll() is None and len(survivors(marker)) < 3 and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(1.0)  # inside a scene
    assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
    busy = survivors(marker)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert_gone(marker, f"pipeline synth killed with {len(busy)} processes")
