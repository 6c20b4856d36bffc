"""Scenes, renderer and the gymnasium environment (sim/scenes.py, sim/render.py, sim/env.py).

Tiny scenes (120 m, 3-m cells) and short episodes: the real geometry, Embree and
python-fcl, only smaller.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from poses.quaternion import to_matrix
from sim.env import DroneEnv, EnvConfig, StartConfig, pose_from_angles
from sim.heuristics import OrbitPolicy, StraightPolicy
from sim.render import SceneRenderer, make_camera
from sim.scenes import (
    BUILDING, METAL, NATURAL_TYPES, ROCK, SCENE_TYPES, TREE, WATER, Scene, SceneConfig, SceneId,
    make_scene, scene_ids, split_of,
)

TINY = SceneConfig(size_m=120.0, cell_m=3.0)


def tiny_env(**kw) -> DroneEnv:
    cfg = dict(scene=TINY, seconds=2.0, resolution="168x294", start=StartConfig(clear_ahead_m=10.0))
    cfg.update(kw)
    return DroneEnv(EnvConfig(**cfg))


def test_every_scene_type_builds_with_obstacles_in_the_flight_band():
    for kind in SCENE_TYPES:
        scene = make_scene(kind, 1_000_000 + SCENE_TYPES.index(kind), TINY)
        assert scene.faces.max() < len(scene.vertices) and scene.colors.shape == scene.vertices.shape
        assert np.isfinite(scene.vertices).all() and (scene.colors >= 0).all() and (scene.colors <= 1).all()
        obstacles = np.isin(scene.materials, [TREE, ROCK, BUILDING, METAL])
        assert obstacles.any(), kind
        if kind == "city":
            assert {"buildings", "poles", "wires"} <= set(scene.counts)
            assert scene.vertices[:, 2].max() > 140  # the tower
    assert (make_scene("coast", 3, TINY).materials == WATER).any()


def test_same_seed_same_scene_other_seed_other_scene():
    a, b = make_scene("forest", 1_000_005, TINY), make_scene("forest", 1_000_005, TINY)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
    assert np.array_equal(a.colors, b.colors)
    c = make_scene("forest", 1_000_016, TINY)
    assert a.vertices.shape != c.vertices.shape or not np.array_equal(a.vertices, c.vertices)


def test_training_and_evaluation_seeds_are_disjoint():
    train, evaluation = scene_ids("train", 500), scene_ids("eval", 500)
    assert not {s.seed for s in train} & {s.seed for s in evaluation}
    assert {split_of(s.seed) for s in train} == {"train"} and {s.split for s in evaluation} == {"eval"}
    assert {s.kind for s in evaluation[:11]} == set(SCENE_TYPES)
    env = tiny_env(split="train")
    with pytest.raises(ValueError, match="eval split"):
        env.reset(options={"scene": evaluation[0], "start": 0})


def ray_triangles(origin, direction, tri) -> float:
    """Distance to the nearest of the triangles (T, 3, 3) along a unit ray (inf: none)."""
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = np.cross(direction, e2)
    det = (e1 * p).sum(1)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1 / np.where(ok, det, 1), 0)
    s = origin - tri[:, 0]
    u = (s * p).sum(1) * inv
    q = np.cross(s, e1)
    v = (direction * q).sum(1) * inv
    t = (e2 * q).sum(1) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-6)
    return float(t[hit].min()) if hit.any() else float("inf")


def test_depth_is_the_ray_cast_distance_along_the_optical_axis():
    """Depth against an independent ray cast (Möller–Trumbore over every triangle, in
    numpy) and against the hit point's z in the camera frame."""
    scene = make_scene("canyon", 1_000_001, SceneConfig(size_m=60.0, cell_m=4.0, density=3.0))
    camera = make_camera("168x294")
    renderer = SceneRenderer(scene, camera)
    center, quat = pose_from_angles([-20.0, -5.0, float(scene.vertices[:, 2].max()) + 4], 0.3, -0.5)
    R = to_matrix(quat)
    image, depth = renderer.render(R, center)
    assert image.shape == (168, 294, 3) and depth.shape == (168, 294) and depth.dtype == np.float32
    rng = np.random.default_rng(0)
    rows, cols = rng.integers(0, 168, 40), rng.integers(0, 294, 40)
    rays = camera.rays_cam().reshape(168, 294, 3)[rows, cols]
    dirs = rays @ R.T
    tri = scene.vertices[scene.faces].astype(float)
    checked = 0
    for k in range(40):
        t = ray_triangles(center, dirs[k], tri)
        if not np.isfinite(t):
            assert depth[rows[k], cols[k]] == renderer.shading.far_m
            continue
        nearest = center + t * dirs[k]
        z_cam = (R.T @ (nearest - center))[2]
        assert depth[rows[k], cols[k]] == pytest.approx(z_cam, rel=1e-4, abs=1e-3)
        assert z_cam == pytest.approx(np.linalg.norm(nearest - center) * rays[k, 2], rel=1e-6)
        checked += 1
    assert checked > 20


def test_same_seed_same_images_and_poses():
    def episode(seed):
        env = tiny_env()
        obs, info = env.reset(seed=seed)
        frames = [obs["image"]]
        policy = OrbitPolicy()
        policy.reset(obs)
        for _ in range(3):
            obs, *_ = env.step(policy.select_action(obs))
            frames.append(obs["image"])
        return info["scene"], np.stack(frames), env.trajectory()

    scene_a, frames_a, (c_a, q_a) = episode(7)
    scene_b, frames_b, (c_b, q_b) = episode(7)
    assert scene_a == scene_b and np.array_equal(frames_a, frames_b)
    assert np.array_equal(c_a, c_b) and np.array_equal(q_a, q_b)
    scene_c, frames_c, _ = episode(8)
    assert scene_c != scene_a or not np.array_equal(frames_a, frames_c)


def test_gymnasium_env_checker_passes():
    from gymnasium.utils.env_checker import check_env

    env = tiny_env(kinds=("plain", "city"), scenes=4)
    check_env(env, skip_render_check=True)


def test_observation_follows_the_policy_contract():
    env = tiny_env(seconds=1.0)
    obs, info = env.reset(options={"scene": "forest-1000005", "start": 1})
    assert obs["image"].dtype == np.uint8 and obs["depth"].dtype == np.float32
    assert np.allclose(obs["position"], 0) and np.allclose(obs["quat"], [1, 0, 0, 0])
    assert obs["step"] == 0 and obs["fpv"] == 0
    obs, reward, terminated, truncated, info = env.step(StraightPolicy().select_action(obs))
    assert reward == 0.0 and obs["step"] == 5
    if not terminated:  # 5 steps of 1 unit straight ahead: z = 5 units, 2.5 m
        assert obs["position"] == pytest.approx([0, 0, 5.0], abs=1e-9)
        centers, _ = env.trajectory()
        assert np.linalg.norm(centers[-1] - centers[0]) == pytest.approx(2.5, abs=1e-9)
    for _ in range(10):
        if terminated or truncated:
            break
        obs, reward, terminated, truncated, info = env.step(StraightPolicy().select_action(obs))
    assert terminated or truncated
    assert env.trajectory()[0].shape[0] <= env.config.max_steps + 1


def wall_scene(distance: float) -> Scene:
    """A 40 × 40 m wall whose near face is ``distance`` metres ahead (+x) of the origin."""
    box = trimesh.creation.box((1.0, 40.0, 40.0))
    box.apply_translation([distance + 0.5, 0, 0])
    V = np.asarray(box.vertices, np.float32)
    return Scene("wall", 0, V, np.asarray(box.faces, np.int32), np.full_like(V, 0.6),
                 np.full(len(box.faces), BUILDING, np.uint8), 40.0)


@pytest.mark.parametrize("fpv, distance", [(False, 7.45), (True, 12.1)])
def test_straight_policy_into_a_wall_collides_at_the_right_step(fpv, distance):
    env = tiny_env(fpv=fpv, seconds=4.0)
    start = pose_from_angles([0.0, 0.0, 0.0], 0.0, 0.0)  # looking along +x
    obs, _ = env.reset(options={"scene": wall_scene(distance), "pose": start})
    policy = StraightPolicy()
    metres_per_step = 1.0 if fpv else 0.5
    expected = math.ceil((distance - env.config.radius_m) / metres_per_step)
    terminated = truncated = False
    frames = 0
    while not (terminated or truncated):
        obs, _, terminated, truncated, info = env.step(policy.select_action(obs))
        frames += 1
    assert terminated and info["collision"]["step"] == expected
    assert frames == math.ceil(expected / 5)
    contact = info["collision"]["center"]
    assert contact[0] == pytest.approx(distance - env.config.radius_m, abs=2e-3)
    centers, _ = env.trajectory()
    assert len(centers) == expected  # start + the free steps before the colliding one
    assert centers[-1][0] == pytest.approx((expected - 1) * metres_per_step)
    # depth straight ahead is the distance to the wall from the last free pose
    assert obs["depth"][84, 147] == pytest.approx(distance - centers[-1][0], abs=0.05)


def test_starts_are_free_and_the_same_for_every_policy():
    env = tiny_env()
    for kind in ("forest", "city"):
        sid = SceneId(kind, 1_000_000 + SCENE_TYPES.index(kind))
        poses = []
        for policy in (StraightPolicy(), OrbitPolicy()):
            env.reset(options={"scene": sid, "start": 3})
            centers, quats = env.trajectory()
            poses.append((centers[0], quats[0]))
            assert not env.world.collider.sphere_hits(centers[0], env.config.start.clearance_m)
        assert np.array_equal(poses[0][0], poses[1][0]) and np.array_equal(poses[0][1], poses[1][1])


def test_a_pre_generated_scene_file_loads_and_flies(tmp_path):
    from sim.scenes import load_scene_file

    scene = make_scene("plain", 1_000_007, TINY)
    mesh = trimesh.Trimesh(scene.vertices, scene.faces, vertex_colors=(scene.colors * 255).astype(np.uint8),
                           process=False)
    mesh.export(tmp_path / "scene.ply")
    loaded = load_scene_file(tmp_path / "scene.ply")
    assert loaded.vertices.shape == scene.vertices.shape and np.array_equal(loaded.faces, scene.faces)
    assert np.abs(loaded.colors - scene.colors).max() <= 1 / 255 + 1e-6
    env = tiny_env()
    obs, _ = env.reset(options={"scene": loaded, "start": 0})
    assert obs["image"].shape == (168, 294, 3) and (obs["depth"] < env.config.shading.far_m).any()


def test_natural_types_are_the_papers_ten():
    assert NATURAL_TYPES == ("arctic", "canyon", "cliff", "coast", "desert", "forest", "mountain",
                             "plain", "river", "snowy_mountain")
