"""The synthetic training set (sim/synth.py, ``pipeline synth``): the final manifest's
schema, ground-truth poses that the stored motions integrate back to, images on disk."""
from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest

from manifests.dataset import FRAME_SCHEMA, MOTION_COLUMNS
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
    assert frames.schema.names == FRAME_SCHEMA.names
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
