"""The optional Blender (Cycles) backend (sim/blender.py). Skipped, with the reason and
how to install it, when no ``bpy`` is reachable (``DRONEMOTION_BPY_PATH``)."""
from __future__ import annotations

import numpy as np
import pytest

from poses.quaternion import to_matrix
from sim.blender import blender_status
from sim.env import DroneEnv, EnvConfig, StartConfig, pose_from_angles
from sim.heuristics import StraightPolicy
from sim.render import SceneRenderer, make_camera
from sim.scenes import SceneConfig, make_scene

TINY = SceneConfig(size_m=120.0, cell_m=3.0)


@pytest.fixture(scope="module", autouse=True)
def needs_bpy():
    status = blender_status()
    if status:
        pytest.skip(status)


def test_cycles_renders_the_same_scene_as_embree():
    from sim.blender import BlenderRenderer

    scene = make_scene("forest", 1_000_005, TINY)
    camera = make_camera("168x294")
    embree = SceneRenderer(scene, camera)
    top = float(scene.vertices[:, 2].max())
    center, quat = pose_from_angles([-30.0, -10.0, top + 10], 0.3, -0.35)
    R = to_matrix(quat)
    expected, depth = embree.render(R, center)
    blender = BlenderRenderer(scene, samples=2)
    try:
        image = blender.render(R, center, camera)
    finally:
        blender.close()
    assert image.shape == expected.shape and image.dtype == np.uint8
    # same geometry and colours: where Embree sees sky Cycles sees the (bright, bluish) world;
    # below, the grey levels follow each other
    sky = depth == embree.shading.far_m
    assert sky.any() and (~sky).any()
    gray = lambda a: a.astype(float).mean(2)  # noqa: E731
    assert gray(image)[sky].mean() > gray(image)[~sky].mean() + 30
    corr = np.corrcoef(gray(image)[~sky], gray(expected)[~sky])[0, 1]
    assert corr > 0.5, corr


def test_environment_with_the_blender_backend():
    env = DroneEnv(EnvConfig(scene=TINY, seconds=1.0, resolution="168x294", backend="blender",
                             start=StartConfig(clear_ahead_m=10.0)))
    try:
        obs, _ = env.reset(options={"scene": "plain-1000007", "start": 0})
        obs, _, terminated, truncated, _ = env.step(StraightPolicy().select_action(obs))
        assert obs["image"].shape == (168, 294, 3) and obs["depth"].shape == (168, 294)
        assert obs["image"].std() > 5
    finally:
        env.close()
