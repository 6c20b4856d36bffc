"""``wall-ahead`` (issue 19): a start set that blind turning and climbing cannot pass.

On ``obstacle-ahead`` a steady blind turn (a learned policy's mean yaw) passed about half
of the blocks, so a collision rate there could not tell eyes from a lucky bias. Here the
wall is too tall to climb and open at one end only, left or right at random: anything
blind passes on at most the starts whose open end lies on its side, while a planner that
looks (the synthetic flights' own) passes every one.
"""
from __future__ import annotations

import math

import numpy as np

from poses.quaternion import to_matrix
from sim.env import load_world
from sim.evaluate import EvalConfig, evaluate
from sim.planner import Intent, ReactivePlanner
from sim.scenes import SceneConfig, SceneId
from sim.starts import WALL_AHEAD, episode_start, passed_block, turned_to_open_side

SMALL = SceneConfig(size_m=240.0)


def _frame(quat):
    """Unit heading of the view (level) and the unit vector to its left."""
    f = to_matrix(quat)[:, 2]
    heading = np.array([f[0], f[1], 0.0]) / np.linalg.norm(f[:2])
    return heading, np.array([-heading[1], heading[0], 0.0])


def test_the_wall_blocks_the_line_of_flight_and_is_open_at_one_end_only():
    sid = SceneId("plain", 1_000_007)
    base = load_world(sid, SMALL)
    sides = set()
    for k in range(6):
        world, (center, quat), placed = episode_start(base, sid, k, False, "wall-ahead")
        _, (c_block, _), block_placed = episode_start(base, sid, k, False, "obstacle-ahead")
        wall = placed["obstacle"]
        assert np.array_equal(center, c_block)  # the same start as every other set
        assert wall["distance_m"] == block_placed["obstacle"]["distance_m"]  # and the same distance draw
        assert 50.0 <= wall["width_m"] <= 70.0 and 2.0 <= wall["near_edge_m"] <= 8.0
        sides.add(wall["open_side"])
        heading, left = _frame(quat)
        d, far = wall["distance_m"], wall["distance_m"] + wall["thickness_m"]
        open_sign = 1.0 if wall["open_side"] == "left" else -1.0
        # level rays along the heading: the line of flight and the closed side meet the wall at d,
        # a line 2 m past the open end goes by it
        for lateral, blocked in ((0.0, True), (-open_sign * 15.0, True), (open_sign * (wall["near_edge_m"] + 2.0), False)):
            origin = (center + left * lateral)[None].astype(np.float32)
            hit = world.renderer.cast(origin, heading[None].astype(np.float32))
            bare = base.renderer.cast(origin, heading[None].astype(np.float32))
            if bare.hit[0] and bare.t[0] < far + 1.0:
                continue  # the scene's own terrain is in the way of this ray: it says nothing of the wall
            if blocked:
                assert hit.hit[0] and abs(hit.t[0] - d) < 0.1, (k, lateral, hit.t[0], d)
            else:
                assert not hit.hit[0] or hit.t[0] > far, (k, lateral, hit.t[0], far)
        # too tall to climb: a ray 45° up from the start still meets it
        up = (heading * math.cos(math.radians(45)) + np.array([0, 0, math.sin(math.radians(45))]))
        hit = world.renderer.cast(center[None].astype(np.float32), up[None].astype(np.float32))
        assert hit.hit[0] and hit.t[0] * math.cos(math.radians(45)) < far + 0.1
        assert wall["top_m"] - center[2] > math.tan(math.radians(WALL_AHEAD.climb_deg)) * d
    assert sides == {"left", "right"}  # both ends occur


def test_passed_and_open_side_are_read_off_the_path():
    block = {"yaw_rad": 0.0, "start_xy": [0.0, 0.0], "distance_m": 20.0, "thickness_m": 3.0, "open_side": "left"}
    around_left = np.array([[0, 0, 5], [12, 6, 5], [30, 9, 5]], float)
    short = np.array([[0, 0, 5], [12, 6, 5], [22, 9, 5]], float)
    circled = np.array([[0, 0, 5], [8, 8, 5], [0, 16, 5], [-8, 8, 5], [0, 0.5, 5]], float)
    assert passed_block(around_left, False, block) and turned_to_open_side(around_left, block)
    assert not passed_block(around_left, True, block)  # touched: not past it, wherever it ended
    assert not passed_block(short, False, block)  # 22 m < the far face at 23 m
    assert not passed_block(circled, False, block) and not turned_to_open_side(circled, block)  # 0.5 m < 1 m
    right = {**block, "open_side": "right"}
    assert not turned_to_open_side(around_left, right)
    assert turned_to_open_side(around_left * [1, -1, 1], right)
    assert turned_to_open_side(around_left, {k: v for k, v in block.items() if k != "open_side"}) is None


def test_a_planner_that_looks_passes_every_wall_on_its_open_side():
    sid = SceneId("plain", 1_000_007)
    base = load_world(sid, SMALL)
    for k in range(4):
        world, (center, quat), placed = episode_start(base, sid, k, False, "wall-ahead")
        heading, _ = _frame(quat)
        yaw = math.atan2(heading[1], heading[0])
        plan = ReactivePlanner(world.collider).fly(center, yaw, 7.0, lambda s: Intent(yaw, 0.0, 7.0), 150)
        swept = any(world.collider.segment_hits(a, b, 0.3) for a, b in zip(plan.centers[:-1], plan.centers[1:]))
        wall = placed["obstacle"]
        assert not swept, k
        assert passed_block(plan.centers, False, wall), (k, wall)
        assert turned_to_open_side(plan.centers, wall), (k, wall)


def test_no_blind_policy_passes_more_than_half_of_the_walls(tmp_path):
    """straight, orbit, the mean motion, steady turns both ways and a steep climb: each gets
    past the wall on at most half the starts; the report carries both new columns."""
    blind = ["straight", "orbit", "constant:0.0,-0.35,0.85,0,0,0",
             "left=constant:0.0,-0.21,0.79,0,-0.0105,0", "right=constant:0.0,-0.21,0.79,0,0.0105,0",
             "hard-left=constant:0.0,-0.21,0.79,0,-0.03,0", "climb=constant:0.0,-0.9,0.79,0,0,0"]
    config = EvalConfig(scenes=4, starts=3, seconds=10.0, kinds=("forest", "city", "plain", "desert"),
                        resolution="64x112", jobs=2, plots=False, bootstrap=200, scene=SMALL,
                        start_set="wall-ahead", constant=False)
    report = evaluate(blind, config, tmp_path / "report", progress=False)
    policies = report["summary"]["policies"]
    assert len(policies) == len(blind)
    for name, stats in policies.items():
        assert stats["passed"]["mean"] <= 50.0, (name, stats["passed"])
    sides = [e["obstacle"]["open_side"] for e in report["episodes"] if e["policy"] == "straight"]
    assert 0 < sides.count("left") < len(sides)
    assert all(isinstance(e["passed"], bool) and isinstance(e["open_side_turn"], bool) for e in report["episodes"])
    text = (tmp_path / "report" / "report.md").read_text()
    assert "passed the block (%)" in text and "to the open side" in text


def test_a_report_without_a_block_has_no_passed_column():
    from sim.evaluate import summarize

    records = [{"policy": p, "scene": "plain-1", "kind": "plain", "start": k, "collided": k == 0, "dv": 0.1, "dw": 0.1,
                "flight_time_s": 10.0, "distance_m": 70.0, "episode_s": 0.4} for p in ("a", "b") for k in range(3)]
    summary = summarize(records, 100)
    assert "passed" not in summary["policies"]["a"] and "passed" not in summary["pairs"][0]
    blocked = [{**r, "passed": r["policy"] == "a", "open_side_turn": None} for r in records]
    summary = summarize(blocked, 100)
    assert summary["policies"]["a"]["passed"]["mean"] == 100.0 and summary["pairs"][0]["passed"]["mean"] == 100.0
    assert "open_side_turn" not in summary["policies"]["a"]  # None on every episode: obstacle-ahead's blocks


def test_synth_refuses_a_wall_share_without_blocked_flights(tmp_path, capsys):
    from app.cli import main

    assert main(["synth", "--flights", "2", "--wall-share", "0.5", "--workdir", str(tmp_path / "w")]) == 2
    assert "--wall-share needs --obstacle-share" in capsys.readouterr().err
    assert not (tmp_path / "w").exists()
