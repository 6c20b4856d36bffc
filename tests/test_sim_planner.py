"""Flights that avoid (issue 19): the reactive planner (sim/planner.py) and the synthetic
flights it plans (sim/synth.py), and the horizon skirt (no frame shows past the edge)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from poses.quaternion import to_matrix
from sim.collision import SweptSphereCollider
from sim.env import World, load_world
from sim.planner import Intent, ReactivePlanner
from sim.render import SceneRenderer, make_camera
from sim.scenes import BUILDING, GROUND, Scene, SceneConfig, SceneId
from sim.synth import FLIGHT_TYPES, SynthConfig, draw_flight, flight_is_valid, flight_summary

SMALL = SceneConfig(size_m=240.0)


def wall_world(x0=30.0, half_width=25.0, height=150.0) -> World:
    """Flat ground and a tall wall across the +x direction at x0..x0+2 (|y| ≤ half_width)."""
    ground = np.array([[-500, -500, 0], [500, -500, 0], [500, 500, 0], [-500, 500, 0]], float)
    gf = np.array([[0, 1, 2], [0, 2, 3]])
    x1 = x0 + 2.0
    box = np.array([[x, y, z] for z in (-1.0, height) for y in (-half_width, half_width) for x in (x0, x1)])
    bf = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                   [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]]) + 4
    V = np.concatenate([ground, box]).astype(np.float32)
    F = np.concatenate([gf, bf]).astype(np.int32)
    mats = np.r_[np.full(2, GROUND), np.full(12, BUILDING)].astype(np.uint8)
    scene = Scene("wall", 0, V, F, np.full((len(V), 3), 0.6, np.float32), mats, 1000.0)
    return World(scene, SceneRenderer(scene), SweptSphereCollider(V, F, 1.0))


def test_a_reactive_flight_turns_away_from_a_wall_across_its_path_and_never_touches_it():
    world = wall_world()
    start, speed = np.array([0.0, 0.0, 10.0]), 8.0
    assert world.collider.segment_hits(start, start + [80.0, 0, 0])  # flown blind, it would hit the wall

    def straight_on(state):  # the intention: +x at 8 m/s, 10 m up
        return Intent(0.0, float(np.clip(math.atan2(10.0 - state.position[2], speed * 1.5), -0.3, 0.3)), speed)

    plan = ReactivePlanner(world.collider).fly(start, 0.0, speed, straight_on, 150)
    c = plan.centers
    for a, b in zip(c[:-1], c[1:]):  # never closer than the synthetic set's 1-m clearance
        assert not world.collider.segment_hits(a, b, 1.0)
    assert min(world.collider.distance(p) for p in c) > 1.0
    # it turned (not only climbed): a turn event, a heading ≥ 20° off, before it came within 10 m
    turns = [e for e in plan.events if "turn" in e["kind"]]
    assert turns and abs(turns[0]["turn_deg"]) >= 14.9
    first = turns[0]["step"]
    assert c[first, 0] < 30.0 - 10.0
    assert np.abs(np.degrees(plan.headings)).max() >= 20
    assert c[:, 2].max() < 60  # the wall is 150 m tall: it went round, not over
    # it went past the wall's end and then resumed its intention (heading back near +x)
    beyond = c[:, 0] > 33.0
    assert beyond.any() and np.all(np.abs(c[beyond, 1]) > 25.0)
    assert abs(math.degrees(plan.headings[-1])) < 15
    assert plan.avoiding.any() and not plan.avoiding[:3].any()


def test_every_flight_type_keeps_its_clearance_and_flies_at_the_simulators_scale():
    config = SynthConfig(seconds=4.0, scene=SMALL, tries=60)
    summaries = []
    for scene in (SceneId("forest", 5), SceneId("city", 10)):
        world = load_world(scene, SMALL, config.shading, config.clearance_m)
        for kind in FLIGHT_TYPES:
            rng = np.random.default_rng([2, FLIGHT_TYPES.index(kind)])
            flight = draw_flight(world, rng, SynthConfig(seconds=4.0, scene=SMALL, types=(kind,), tries=60), kind)
            assert flight.kind == kind and flight_is_valid(world, flight, config) is None
            s = flight_summary(world, flight, {"clip_id": f"{scene}/{kind}", "trajectory_id": "x"})
            assert s["min_clearance_m"] >= config.clearance_m - 1e-3, s  # no flight touches anything
            assert 0.5 <= s["unit_ratio"] <= 1.5, s  # 1 unit ≈ 0.5 m (FPV 1.0 m) within ±50 %
            summaries.append(s)
    assert any(s["avoided"] for s in summaries)  # the planner had something to avoid


def below_horizon_misses(renderer, center, R, camera, margin_deg=0.5) -> int:
    """Pixels whose ray points more than ``margin_deg`` below the horizon and hits nothing."""
    rays = renderer.camera_rays(camera)
    dirs = rays[:, 0:1] * R[:, 0] + rays[:, 1:2] * R[:, 1] + rays[:, 2:3] * R[:, 2]
    hits = renderer.cast(np.asarray(center, np.float32), dirs.astype(np.float32))
    below = dirs[:, 2] / np.linalg.norm(dirs, axis=1) < -math.sin(math.radians(margin_deg))
    return int((below & ~hits.hit).sum())


@pytest.mark.parametrize("kind", ["mountain", "coast", "city"])
def test_no_frame_shows_past_the_scene_edge(kind):
    from sim.env import pose_from_angles

    world = load_world(SceneId(kind, 3), SMALL)
    camera = make_camera("48x80")
    half = SMALL.size_m / 2
    # the worst views: at the edge, high up, looking out across it, level to 20° down
    for yaw in np.linspace(0, 2 * np.pi, 8, endpoint=False):
        xy = 0.85 * half * np.array([math.cos(yaw), math.sin(yaw)])
        ground = float(world.renderer.cast(np.array([[*xy, 500.0]], np.float32),
                                           np.array([[0, 0, -1.0]], np.float32)).t[0])
        for height, pitch in ((60.0, 0.0), (60.0, -10.0), (25.0, -20.0)):
            center, quat = pose_from_angles([*xy, 500.0 - ground + height], yaw, math.radians(pitch))
            assert below_horizon_misses(world.renderer, center, to_matrix(quat), camera) == 0, (yaw, height, pitch)
    # and every image frame of synthetic flights through it
    config = SynthConfig(seconds=4.0, scene=SMALL, tries=60)
    for k, flight_type in enumerate(("flyover", "reveal", "fpv_dive")):
        flight = draw_flight(world, np.random.default_rng([7, k]), config, flight_type)
        cam = make_camera("48x80", flight.fpv)
        for i in range(0, len(flight.centers), 5):
            assert below_horizon_misses(world.renderer, flight.centers[i], to_matrix(flight.quats[i]), cam) == 0


def test_flights_with_a_block_ahead_see_it_fly_past_it_and_the_others_stay_the_same_flights():
    """``SynthConfig.obstacle_share``: the evaluation's obstacle-ahead block in front of a
    training flight's start. The block is in the images (the depth straight ahead is the
    block's distance), flying on blind would hit it, the flight never touches it, and a
    flight drawn without a block is the very flight (same spec, same path) of share 0."""
    from sim.synth import scene_flights

    scene = SceneId("plain", 4)
    world = load_world(scene, SMALL)
    plain = SynthConfig(seconds=7.0, scene=SMALL, tries=60, types=("flyover", "street", "follow_terrain"))
    mixed = SynthConfig(**{**plain.__dict__, "obstacle_share": 0.5})
    before = {i: (f, spec) for i, f, spec in scene_flights(world, scene, list(range(8)), plain)}
    blocked, reached, avoided = 0, [], []
    for i, flight, spec in scene_flights(world, scene, list(range(8)), mixed):
        if flight.obstacle is None:  # drawn without a block: the share-0 flight
            assert spec == before[i][1] and np.allclose(flight.centers, before[i][0].centers)
            continue
        blocked += 1
        assert spec["obstacle"]["distance_m"] == [10.0, 40.0] and spec != before[i][1]
        flown = flight.world
        assert flown is not world and flight_is_valid(flown, flight, mixed) is None
        assert flight_is_valid(world, flight, mixed) is None  # and clear of the scene itself
        s = flight_summary(flown, flight, {"clip_id": f"{scene}/{i}", "trajectory_id": "x"})
        assert s["min_clearance_m"] >= mixed.clearance_m - 1e-3 and s["obstacle_ahead"] == flight.obstacle
        # seen: straight ahead the first image's depth is the block's near face (10–40 m)
        c0, R0 = flight.centers[0], to_matrix(flight.quats[0])
        _, depth = flown.renderer.render(R0, c0, make_camera("48x80"))
        ahead = float(np.median(depth[20:28, 36:44]))
        d = flight.obstacle["distance_m"]
        assert d - 1.0 <= ahead * math.cos(math.asin(min(1.0, abs(R0[2, 2])))) <= d + 6.0, (ahead, d)
        # in the way: the start's level heading, flown on blind for 45 m, meets it
        heading = R0[:, 2] * [1, 1, 0] / np.linalg.norm(R0[:2, 2])
        assert flown.collider.segment_hits(c0, c0 + 45.0 * heading, 1.0)
        assert not world.collider.segment_hits(c0, c0 + min(d - 1.0, 9.0) * heading, 1.0)
        travelled = float(np.linalg.norm(np.diff(flight.centers, axis=0), axis=1).sum())
        reached.append(travelled > d + 10.0)
        avoided.append(s["avoided"])
    assert 2 <= blocked <= 6
    # every flight that got as far as the block made a manoeuvre for it (turned, climbed or slowed)
    assert sum(reached) >= 2 and all(a for a, r in zip(avoided, reached) if r), (avoided, reached)


def test_a_training_flight_with_a_wall_ahead_turns_to_its_open_end():
    """``SynthConfig.wall_share``: some blocked flights get ``wall-ahead``'s wall, open at one
    end only, so the data shows which way to turn; the other blocked flights keep their
    centred block and the flights without a block are the same flights as at share 0."""
    from sim.synth import scene_flights

    scene = SceneId("plain", 4)
    world = load_world(scene, SMALL)
    blocked = SynthConfig(seconds=7.0, scene=SMALL, tries=60, types=("flyover", "street"), obstacle_share=0.7)
    walled = SynthConfig(**{**blocked.__dict__, "wall_share": 0.6})
    before = {i: spec for i, _, spec in scene_flights(world, scene, list(range(8)), blocked)}
    walls, around = 0, []
    for i, flight, spec in scene_flights(world, scene, list(range(8)), walled):
        if flight.obstacle is None or "open_side" not in flight.obstacle:
            assert spec == before[i]  # no block, or the centred one: the same flight
            continue
        walls += 1
        assert spec["obstacle"]["near_edge_m"] == [2.0, 8.0] and spec != before[i]
        s = flight_summary(flight.world, flight, {"clip_id": f"{scene}/{i}", "trajectory_id": "x"})
        assert s["min_clearance_m"] >= walled.clearance_m - 1e-3
        travelled = float(np.linalg.norm(np.diff(flight.centers, axis=0), axis=1).sum())
        if travelled > flight.obstacle["distance_m"] + 10.0:  # got as far as the wall
            assert s["avoided"], (i, flight.obstacle)
            around.append(s["open_side_turn"])
    # most went round the open end; a low street flight that meets the wall close can pick the
    # long way (the planner's 5-s look is shorter than the wall: docs/SIMULATOR.md)
    assert walls >= 2 and len(around) >= 2 and sum(around) >= 2 / 3 * len(around), around
