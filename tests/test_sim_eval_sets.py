"""An evaluation that needs eyes (issue 19) and short policy labels (issue 22):
the ``constant`` row, the ``obstacle-ahead`` start set, paired differences for every pair,
``LABEL=`` policy names and reports without absolute paths (sim/evaluate.py, sim/starts.py)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from poses.quaternion import to_matrix
from sim.env import StartConfig, load_world
from sim.evaluate import (
    MOTION_MEANS, POLICIES, EvalConfig, evaluate, paired_differences, parse_policy, public_text, register_policy,
)
from sim.heuristics import SYNTH_MEAN_MOTION, ConstantPolicy, mean_motion_of
from sim.scenes import SceneConfig, SceneId
from sim.starts import episode_start

SMALL = SceneConfig(size_m=240.0)
MEAN_MOTION = (0.0, -0.35, 0.85, 0.0, 0.0, 0.0)
"""A mean motion like a training set's: cameras pitched ≈ 25° down flying level climb ≈ 22°
above their optical axis (v_y is up-negative in the camera frame)."""


def test_obstacle_ahead_sits_10_to_40_m_along_the_view_and_is_seen_and_hit():
    sid = SceneId("plain", 1_000_007)
    base = load_world(sid, SMALL)
    for k in range(3):
        world, (center, quat), placed = episode_start(base, sid, k, False, "obstacle-ahead")
        same, (c0, q0), nothing = episode_start(base, sid, k, False, "training")
        assert same is base and nothing == {} and np.array_equal(c0, center) and np.array_equal(q0, quat)
        d = placed["obstacle"]["distance_m"]
        assert 10.0 <= d <= 40.0
        R = to_matrix(quat)
        level = np.array([R[0, 2], R[1, 2], 0.0]) / np.linalg.norm(R[:2, 2])
        # a level ray from the start meets the block at its distance; the bare scene is free there
        hit = world.renderer.cast(center[None].astype(np.float32), level[None].astype(np.float32))
        assert hit.t[0] == pytest.approx(d, abs=0.05) or hit.t[0] < d
        assert base.renderer.cast(center[None].astype(np.float32), level[None].astype(np.float32)).t[0] > d or \
            hit.t[0] < d
        # rendered: the view's centre column shows it at that depth; the collider has it
        image, depth = world.renderer.render(R, center)
        h, w = depth.shape
        assert depth[: h // 2, w // 2].min() < d / 0.6  # above the centre, the block (not sky or far ground)
        assert world.collider.segment_hits(center, center + level * (d + 1.0))
        assert not world.collider.sphere_hits(center, 1.0)


def test_obstacle_ahead_makes_straight_and_constant_collide_on_at_least_half(tmp_path):
    stats = tmp_path / "stats.json"
    stats.write_text(json.dumps({"motion_columns": ["vx", "vy", "vz", "wx", "wy", "wz"],
                                 "motion_mean": list(MEAN_MOTION)}))
    config = EvalConfig(scenes=4, starts=2, seconds=5.0, kinds=("forest", "city", "plain", "desert"),
                        resolution="96x160", jobs=1, plots=False, bootstrap=300, scene=SMALL,
                        start_set="obstacle-ahead", constant_stats=str(stats))
    report = evaluate(["straight", "orbit"], config, tmp_path / "report", progress=False)
    rates = {p: s["collided"]["mean"] for p, s in report["summary"]["policies"].items()}
    assert set(rates) == {"straight", "orbit", "constant"}
    assert rates["straight"] >= 50.0 and rates["constant"] >= 50.0, rates
    assert report["constant"]["motion"] == pytest.approx(MEAN_MOTION)
    assert all(10 <= e["obstacle"]["distance_m"] <= 40 and e["start_set"] == "obstacle-ahead"
               for e in report["episodes"])
    # every pair of policies, paired over the same 8 starts
    pairs = {(d["a"], d["b"]): d for d in report["summary"]["pairs"]}
    assert set(pairs) == {("straight", "orbit"), ("straight", "constant"), ("orbit", "constant")}
    assert all(d["starts"] == 8 for d in pairs.values())
    s_o = pairs[("straight", "orbit")]["collided"]
    assert s_o["low"] <= s_o["mean"] <= s_o["high"]
    assert s_o["mean"] == pytest.approx(rates["straight"] - rates["orbit"])
    assert "straight − orbit" in (tmp_path / "report" / "report.md").read_text()


def test_paired_differences_are_per_start_means_with_intervals():
    records = []
    for k in range(8):
        for policy, crashed, dv in (("a", k < 6, 0.1), ("b", k < 2, 0.3), ("c", False, float("nan") if k == 0 else 0.2)):
            records.append({"policy": policy, "scene": "forest-1000005", "start": k, "collided": crashed,
                            "dv": dv, "dw": 0.0, "flight_time_s": 10.0})
    pairs = {(d["a"], d["b"]): d for d in paired_differences(records, ["a", "b", "c"], 400)}
    assert list(pairs) == [("a", "b"), ("a", "c"), ("b", "c")]
    assert pairs[("a", "b")]["collided"]["mean"] == pytest.approx(50.0)
    assert pairs[("a", "c")]["collided"]["mean"] == pytest.approx(75.0)
    assert pairs[("a", "c")]["dv"]["n"] == 7 and pairs[("a", "c")]["dv"]["mean"] == pytest.approx(-10.0)
    assert pairs[("a", "b")]["collided"]["low"] > 0  # 4 of 8 starts differ, all the same way


def test_constant_flies_a_stats_json_mean_and_refuses_a_file_without_it(tmp_path):
    (tmp_path / "stats.json").write_text(json.dumps({"motion_mean": [0.1, -0.3, 0.9, 0.01, 0.0, 0.0]}))
    assert mean_motion_of(str(tmp_path)) == (0.1, -0.3, 0.9, 0.01, 0.0, 0.0)
    action = ConstantPolicy(mean_motion_of(str(tmp_path / "stats.json"))).select_action({})
    assert action.shape == (5, 6) and np.allclose(action, [0.1, -0.3, 0.9, 0.01, 0.0, 0.0])
    (tmp_path / "bad.json").write_text(json.dumps({"motion_std": [1] * 6}))
    with pytest.raises(ValueError, match=r"bad.json: field 'motion_mean'"):
        mean_motion_of(str(tmp_path / "bad.json"))



def test_a_policy_list_keeps_the_six_numbers_of_a_constant_together():
    from app.sim_commands import split_policies

    assert split_policies("straight, blind=constant:0.35,-0.63,-1.5e-2,0,.5,+1 ,orbit:40") == [
        "straight", "blind=constant:0.35,-0.63,-1.5e-2,0,.5,+1", "orbit:40"]
    assert split_policies("straight,,orbit") == ["straight", "orbit"]


class Toy:
    """A 'learned' policy defined outside sim/: its argument is a checkpoint path."""

    def __init__(self, path):
        self.path = path

    def reset(self, observation, fpv=None):
        pass

    def select_action(self, observation):
        a = np.zeros((5, 6))
        a[:, 2] = 0.8
        return a


def toy_factory(arg):
    return Toy(arg)


def toy_mean(arg):
    return (0.0, -0.2, 0.9, 0.0, 0.0, 0.0)


def test_policy_labels_name_rows_plots_and_videos_and_no_report_holds_an_absolute_path(tmp_path):
    from app.cli import main

    assert parse_policy("dvgformer:/x/runs/dvg-big/checkpoint.pt") == ("dvg-big", "dvgformer:/x/runs/dvg-big/checkpoint.pt")
    assert parse_policy("fast=straight:1.5") == ("fast", "straight:1.5")
    assert parse_policy("orbit:25") == ("orbit:25", "orbit:25")
    # an @ARG after the checkpoint (foresight's blend) is not part of its folder's name
    ramp = "dvgformer-foresight-ramp:docs/checkpoints/dvgformer-w2NH-step1000@0.5"
    assert parse_policy(ramp) == ("dvgformer-w2NH-step1000", ramp)
    assert parse_policy("dvgformer-foresight:/x/runs/dvg/checkpoint@1")[0] == "dvg"
    ckpt = tmp_path / "runs" / "run7" / "checkpoint.pt"
    ckpt.parent.mkdir(parents=True)
    ckpt.write_bytes(b"not a real checkpoint")
    register_policy("toy", toy_factory, motion_mean=toy_mean)
    try:
        out = tmp_path / "report"
        rc = main(["evaluate", "--policy", f"toy:{ckpt}", "--policy", "fast=straight:1.5", "--scenes", "1",
                   "--starts", "1", "--seconds", "1", "--out", str(out), "--scene-size", "120", "--kinds", "city",
                   "--resolution", "96x160", "--jobs", "1", "--no-progress", "--video"])
        assert rc == 0
        report = json.loads((out / "report.json").read_text())
        assert report["policies"] == ["run7", "fast", "constant"] and report["learned"] == ["run7"]
        assert report["constant"]["source"] == "the statistics of run7's checkpoint"
        assert report["constant"]["motion"] == pytest.approx(toy_mean(None))
        assert {e["policy"] for e in report["episodes"]} == {"run7", "fast", "constant"}
        assert {e["video"].rsplit("-", 1)[-1] for e in report["episodes"]} == {"run7.mp4", "fast.mp4", "constant.mp4"}
        for e in report["episodes"]:
            assert (out / e["video"]).is_file() and (out / e["plot"]).is_file()
        md = (out / "report.md").read_text()
        assert "| run7 | 1 |" in md and "| fast | 1 |" in md and "| constant | 1 |" in md
        for text in ((out / "report.json").read_text(), md):
            assert str(tmp_path) not in text and "/tmp/" not in text and "/work/" not in text
        # two rows with one label are refused, naming the label
        assert main(["evaluate", "--policy", "a=straight", "--policy", "a=orbit", "--out", str(tmp_path / "x"),
                     "--no-progress"]) == 2
    finally:
        POLICIES.pop("toy")
        MOTION_MEANS.pop("toy")
    assert public_text(f"--out {tmp_path}/r --policy dvgformer:/abs/runs/dvg/checkpoint.pt") == \
        "--out …/" + tmp_path.name + "/r --policy dvgformer:…/dvg/checkpoint.pt"


def test_training_starts_look_down_like_the_training_flights():
    sid = SceneId("forest", 1_000_005)
    world = load_world(sid, SMALL)
    pitches = []
    for k in range(12):
        _, (center, quat), _ = episode_start(world, sid, k, False)
        pitches.append(np.degrees(np.arcsin(to_matrix(quat)[2, 2])))
    lo, hi = StartConfig().pitch_deg
    assert (lo, hi) == (-40.0, -10.0)
    assert all(lo <= p <= hi for p in pitches) and -35 < np.mean(pitches) < -15


def test_a_labelled_constant_twin_keeps_the_automatic_constant_row():
    from sim.evaluate import with_constant

    blind = "constant:0.35,-0.63,-0.015,0,0.5,1"
    labelled, constant = with_constant([parse_policy("straight"), parse_policy("blind=" + blind)], EvalConfig())
    assert [label for label, _ in labelled] == ["straight", "blind", "constant"]
    assert dict(labelled)["blind"] == blind and constant["motion"] == pytest.approx(SYNTH_MEAN_MOTION)
    # an unlabelled constant:SOURCE *is* the constant row, flown as given
    labelled, constant = with_constant([parse_policy("straight"), parse_policy(blind)], EvalConfig())
    assert labelled == [("straight", "straight"), ("constant", blind)] and constant is None
    with pytest.raises(ValueError, match="other than constant is labelled 'constant'"):
        with_constant([parse_policy("constant=straight")], EvalConfig())
