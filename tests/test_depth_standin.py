"""The depth stand-in (issue 19): synthetic sets store the renderer's depth beside each
image, `--set depth=rendered` trains on it in place of Depth-Anything (which cannot be
downloaded here), and the simulator's policy sees its observation's depth the same way."""
from __future__ import annotations

import numpy as np
import pytest
import torch

import train.testing
from app.cli import main


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    yield from train.testing.one_thread()


@pytest.fixture(scope="module")
def synth_set(tmp_path_factory):
    w = tmp_path_factory.mktemp("synth")
    assert main(["synth", "--flights", "4", "--per-scene", "2", "--seconds", "3", "--scene-size", "240",
                 "--jobs", "1", "--no-progress", "--workdir", str(w)]) == 0
    return w / "dataset"


def settings(**extra):
    base = {"backbones": "tiny", "depth": "rendered", "batch_size": 2, "grad_accum": 1, "max_steps": 2,
            "progress": "false", "data.val_fraction": 0.0, "dvgformer.hidden_size": 32, "dvgformer.n_layer": 1,
            "dvgformer.n_head": 2}
    base.update(extra)
    return [a for k, v in base.items() for a in ("--set", f"{k}={v}")]


def test_the_stored_depth_and_the_policys_depth_take_one_route(tmp_path):
    from dataset.images import depth_map, read_depth, store_depth
    from sim.env import load_world
    from sim.render import make_camera
    from sim.scenes import SceneConfig, scene_ids
    from train.features import pool_depth

    world = load_world(scene_ids("eval", 1, ("forest",))[0], SceneConfig(size_m=240.0))
    R = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
    _, depth = world.renderer.render(R, np.array([0.0, 0.0, 30.0]), make_camera("168x294"))
    _, rel = store_depth(depth, tmp_path)
    stored = read_depth(tmp_path / rel)
    assert stored.shape == (42, 49) and np.array_equal(stored, depth_map(depth))
    assert (stored >= 0).all() and stored.max() > 0  # inverse depth: 0 for the sky, larger is nearer
    torch.testing.assert_close(pool_depth(stored[None]), pool_depth(depth_map(depth)[None]), rtol=0, atol=0)


def test_training_on_rendered_depth_and_flying_it(synth_set, tmp_path, capsys):
    from dataset.images import read_depth
    from dataset.reader import Manifest
    from train.checkpoint import read_checkpoint
    from train.features import FeatureExtractor, features_for, pool_depth
    from train.infer import LearnedPolicy

    m = Manifest(synth_set)
    assert m.depth_path is not None and len(m.depth_path) == len(m.image_sha256)
    table = features_for(m, FeatureExtractor.tiny(0, 32, depth="rendered"), tmp_path / "features")
    first = read_depth(synth_set / m.depth_path[0])
    torch.testing.assert_close(table.depth[0, 0], pool_depth(first[None])[0])
    torch.testing.assert_close(table.depth[0, 1], pool_depth(first[None, :, ::-1].copy())[0])  # the mirror's

    out = tmp_path / "run"
    assert main(["train", "--dataset", str(synth_set), "--out", str(out), *settings()]) == 0
    ckpt = read_checkpoint(out)
    assert ckpt.meta["backbones"]["depth"] == "rendered"
    policy = LearnedPolicy.from_checkpoint(out)
    assert policy.rendered_depth and policy.extractor.depth is None

    from sim.env import DroneEnv, EnvConfig
    from sim.evaluate import run_episode
    from sim.scenes import scene_ids

    env = DroneEnv(EnvConfig(seconds=1.0, resolution="168x294", kinds=("plain",)))
    record = run_episode(env, policy, scene_ids("eval", 1, ("plain",))[0], 0)
    assert record["steps"] > 0 and record["invalid_action"] is None


def test_rendered_depth_on_a_set_without_it_is_a_clear_error(tmp_path, capsys):
    from train.testing import make_tiny_manifest

    dataset = make_tiny_manifest(tmp_path / "w", videos=2, per_video=1, frames=(30, 20))
    assert main(["train", "--dataset", str(dataset), "--out", str(tmp_path / "run"), *settings()]) == 2
    assert "needs the renderer's depth beside every image" in capsys.readouterr().err
