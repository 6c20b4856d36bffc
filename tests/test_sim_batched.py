"""Batched episodes (sim/vector.py, the batch methods of train/infer.py): N episodes flown
at once give what one at a time gives — the same actions to 1e-5 for the same seeds —
while episodes of different lengths leave the batch (one crashes into a wall early).

Tiny random models (the shapes of train/testing.py's tiny configs), a wall scene and
2-s episodes at 168×294 (the size the models were trained on).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

import train.testing
from sim.collision import SweptSphereCollider
from sim.env import EnvConfig, World, pose_from_angles
from sim.render import SceneRenderer
from sim.scenes import BUILDING, Scene, SceneConfig
from sim.vector import EnvBatch, is_batched, run_episodes
from train.baseline import RT1Baseline, RT1Config
from train.data import Normalizer
from train.features import FeatureExtractor
from train.infer import LearnedPolicy, make_decoder
from train.model import DVGFormer, DVGFormerConfig


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    yield from train.testing.one_thread()


HIDDEN = 32  # the tiny backbones' width = the models' dino_dim


def tiny_model(kind: str, max_frames: int = 30):
    torch.manual_seed(3)
    if kind == "rt1":
        return RT1Baseline(RT1Config(hidden_size=32, n_layer=2, n_head=2, dino_dim=HIDDEN, dropout=0.0)).eval()
    # a direct head: a residual one starts at zero and would only copy the (zero) first motion
    return DVGFormer(DVGFormerConfig(hidden_size=32, n_layer=2, n_head=2, dino_dim=HIDDEN, dropout=0.0,
                                     max_frames=max_frames, residual_motion=False)).eval()


NORM = Normalizer([0.0, 0.0, 1.0, 0.0, 0.0, 0.0], [0.3, 0.3, 0.3, 0.02, 0.02, 0.02])
"""Forward at the mean speed (1 unit per step), the model's outputs as the spread."""


def tiny_policy(kind: str) -> LearnedPolicy:
    return LearnedPolicy(tiny_model(kind), NORM, FeatureExtractor.tiny(0, HIDDEN), seed=7)


# ---------------------------------------------------------------- the decoders


@pytest.mark.parametrize("kind, use_cache", [("dvgformer", True), ("dvgformer", False), ("rt1", True)])
def test_a_batched_decoder_whose_rows_leave_gives_each_row_its_own_path(kind, use_cache):
    model = tiny_model(kind, max_frames=6)  # 6-frame context, 3-frame chunk step: two rebuilds in 12 frames
    g = torch.Generator().manual_seed(0)
    B, T = 4, 12
    noise = torch.randn(B, 32, generator=g)
    dino, depth = torch.randn(T, B, 45, HIDDEN, generator=g), torch.rand(T, B, 5, 9, generator=g) + 0.1
    pose = torch.randn(T, B, 3, generator=g), torch.nn.functional.normalize(torch.randn(T, B, 4, generator=g), dim=-1)
    ends = {1: 3, 3: 7}  # row → the last frame it decodes (rows 0 and 2 go on to the end)

    def decoder(rows):
        return make_decoder(model, NORM, noise[rows], fpv=False, use_cache=use_cache, chunk_step=3)

    batched, live = decoder(list(range(B))), list(range(B))
    got = {r: [] for r in range(B)}
    for t in range(T):
        out = batched.step(pose[0][t, live], pose[1][t, live], dino[t, live], depth[t, live])
        for row, r in enumerate(live):
            got[r].append(out[row])
        keep = [row for row, r in enumerate(live) if ends.get(r, T) > t]
        if len(keep) < len(live):
            live = [live[row] for row in keep]
            batched.keep(torch.tensor(keep))
    for r in range(B):
        alone = decoder([r])
        want = [alone.step(pose[0][t, [r]], pose[1][t, [r]], dino[t, [r]], depth[t, [r]])[0]
                for t in range(ends.get(r, T - 1) + 1)]
        assert len(got[r]) == len(want)
        torch.testing.assert_close(torch.stack(got[r]), torch.stack(want), rtol=0, atol=1e-5)
    if kind == "dvgformer":
        assert batched.rebuilds == 2  # rebuilt at frames 6 and 9, after rows had gone


# ---------------------------------------------------------------- closed loop


@pytest.fixture(scope="module")
def wall_world() -> World:
    """A 40 × 40 m wall whose near face is 5 m ahead (+x) of the origin."""
    box = trimesh.creation.box((1.0, 40.0, 40.0))
    box.apply_translation([5.5, 0, 0])
    V = np.asarray(box.vertices, np.float32)
    scene = Scene("wall", 0, V, np.asarray(box.faces, np.int32), np.full_like(V, 0.6),
                  np.full(len(box.faces), BUILDING, np.uint8), 40.0)
    return World(scene, SceneRenderer(scene), SweptSphereCollider(scene.vertices, scene.faces, 0.3))


STARTS = [((0.0, 0.0, 0.0), 0.0), ((-4.0, 2.0, 0.0), 0.0), ((0.0, 0.0, 0.0), np.pi), ((0.0, -3.0, 1.0), np.pi / 2),
          ((-1.0, 0.0, 0.0), 0.3)]
"""(centre, yaw): into the wall from 5 m and from 9 m, away from it, along it, at it obliquely."""


class Recorder:
    """A policy's actions per episode, for either interface (the rows of a batch follow ``keep``)."""

    def __init__(self, policy):
        self.policy, self.actions, self.live = policy, [], []

    def reset(self, observation, fpv=None):
        self.policy.reset(observation, fpv)
        self.actions.append([])

    def select_action(self, observation):
        a = self.policy.select_action(observation)
        self.actions[-1].append(a)
        return a

    def reset_batch(self, observations, fpv=None):
        self.policy.reset_batch(observations, fpv)
        self.live = list(range(len(self.actions), len(self.actions) + len(observations)))
        self.actions += [[] for _ in observations]

    def select_actions(self, observations):
        a = self.policy.select_actions(observations)
        for row, episode in enumerate(self.live):
            self.actions[episode].append(a[row])
        return a

    def keep(self, rows):
        self.policy.keep(rows)
        self.live = [self.live[r] for r in rows]


def options(world):
    return [{"scene": world, "start": k, "pose": pose_from_angles(c, yaw, 0.0)} for k, (c, yaw) in enumerate(STARTS)]


@pytest.mark.parametrize("kind", ["dvgformer", "rt1"])
def test_batched_episodes_equal_one_at_a_time_with_early_crashes(kind, wall_world):
    from sim.evaluate import run_episode

    config = EnvConfig(seconds=2.0, resolution="168x294", scene=SceneConfig(size_m=120.0, cell_m=3.0))
    alone = Recorder(tiny_policy(kind))
    batch = EnvBatch(config, len(STARTS))
    one = [run_episode(env, alone, o["scene"], o["start"], pose=o["pose"]) for env, o in zip(batch.envs, options(wall_world))]
    together = Recorder(tiny_policy(kind))  # a fresh policy: episodes 0..4 again
    assert is_batched(together.policy)
    many = run_episodes(EnvBatch(config, len(STARTS)), together, options(wall_world))

    steps = [r["steps"] for r in one]
    assert one[0]["collided"] and one[0]["collision_step"] < 15  # crashed in the first frames
    assert not one[2]["collided"] and steps[2] == 30  # flew the whole 2 s
    assert len(set(steps)) >= 3  # the batch lost rows at different frames
    for k, (a, b) in enumerate(zip(one, many)):
        assert len(alone.actions[k]) == len(together.actions[k]), f"episode {k}: frames"
        np.testing.assert_allclose(np.array(together.actions[k]), np.array(alone.actions[k]), rtol=0, atol=1e-5,
                                   err_msg=f"episode {k}")
        assert (a["collided"], a["collision_step"], a["steps"]) == (b["collided"], b["collision_step"], b["steps"])
        np.testing.assert_allclose(b["path"]["centers"], a["path"]["centers"], rtol=0, atol=1e-5)
        assert b["batch"] == len(STARTS) and b["episode_cpu_s"] > 0
    # different <Cond> noise per episode: two episodes from the same start would differ
    if kind == "dvgformer":
        first = np.array(alone.actions[2][:2])
        assert np.abs(first - np.array(alone.actions[4][:2])).max() > 1e-6


def batched_factory(arg):
    """A module-level factory (joblib-style) of the tiny DVGFormer policy."""
    return tiny_policy("dvgformer")


def test_evaluate_with_batch_flies_the_episodes_of_the_one_at_a_time_run(tmp_path):
    import sim.evaluate as ev

    ev.register_policy("tinydvg", batched_factory)
    reports = {}
    for batch in (1, 3):
        ev._POLICY_CACHE.clear()  # a fresh policy: its episodes count from 0 in both runs
        config = ev.EvalConfig(scenes=2, starts=2, seconds=1.0, resolution="168x294", jobs=1, batch=batch,
                               plots=False, bootstrap=10, scene=SceneConfig(size_m=120.0, cell_m=3.0),
                               kinds=("forest", "city"))
        reports[batch] = ev.evaluate(["tinydvg", "straight"], config, tmp_path / f"b{batch}", progress=False)
    one, many = reports[1]["episodes"], reports[3]["episodes"]
    assert [(r["policy"], r["scene"], r["start"]) for r in one] == [(r["policy"], r["scene"], r["start"]) for r in many]
    assert len(one) == 2 * 2 * 3  # tinydvg, straight, constant on 4 starts
    for a, b in zip(one, many):
        assert a["steps"] == b["steps"] and a["collided"] == b["collided"]
        np.testing.assert_allclose(b["path"]["centers"], a["path"]["centers"], rtol=0, atol=1e-3)  # rounded to 1e-4
    assert {r.get("batch") for r in many if r["policy"] == "tinydvg"} == {3, 1}  # 4 starts: a batch of 3, then 1
