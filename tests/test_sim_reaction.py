"""``pipeline reaction`` (sim/reaction.py): obstacle-ahead episodes against the same starts
without the block tell a policy that reacts to what it sees from a blind one (issue 19)."""
from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from app.cli import main
from sim.evaluate import EvalConfig, evaluate, register_policy
from sim.heuristics import MOTIONS_PER_FRAME
from sim.reaction import BEFORE_END_STEPS, reaction_report
from sim.scenes import SceneConfig

SMALL = SceneConfig(size_m=240.0)


class WaryPolicy:
    """Flies along its optical axis and climbs steeply whenever the middle of its view is
    nearer than 18 m: the smallest policy that reacts to a block ahead."""

    def reset(self, observation, fpv=None):
        pass

    def select_action(self, observation):
        depth = np.asarray(observation["depth"], float)
        h, w = depth.shape
        middle = depth[h // 3: 2 * h // 3, w // 3: 2 * w // 3]
        near = np.isfinite(middle) & (middle > 0) & (middle < 18.0)
        action = np.zeros((MOTIONS_PER_FRAME, 6))
        action[:, 2] = 1.0
        if near.mean() > 0.2:
            action[:, 1] = -1.5  # camera y points down: negative is up
            action[:, 3] = 0.05  # and pitch up
        return action


def wary_factory(arg):
    return WaryPolicy()


register_policy("wary", wary_factory)


@pytest.fixture(scope="module")
def reports(tmp_path_factory):
    root = tmp_path_factory.mktemp("reaction")
    out = {}
    for start_set in ("obstacle-ahead", "training"):
        config = EvalConfig(scenes=2, starts=2, seconds=4.0, kinds=("plain", "desert"), resolution="96x160",
                            jobs=1, plots=False, bootstrap=200, scene=SMALL, start_set=start_set, constant=False)
        evaluate(["straight", "wary"], config, root / start_set, progress=False)
        out[start_set] = root / start_set / "report.json"
    return out


def test_a_blind_policy_flies_the_same_path_and_a_wary_one_does_not(reports, tmp_path, capsys):
    blocked, clear = (json.loads(reports[s].read_text()) for s in ("obstacle-ahead", "training"))
    report = reaction_report(blocked, clear)["policies"]
    assert report["straight"]["pairs"] == 4
    assert report["straight"]["gap_1s_before_end_m"]["mean"] == 0.0  # no eyes: the very same path
    assert report["straight"]["reacted_share"] == 0.0
    assert report["wary"]["reacted_share"] > 0.0 and report["wary"]["largest_gap_m"]["mean"] > 1.0
    # the command prints the table and writes the JSON
    assert main(["reaction", str(reports["obstacle-ahead"]), str(reports["training"]),
                 "--out", str(tmp_path / "r.json")]) == 0
    assert "| straight | 4 |" in capsys.readouterr().out
    assert json.loads((tmp_path / "r.json").read_text())["policies"] == json.loads(json.dumps(report))


def fake(start_set: str, offset: float = 0.0, steps: int = 40) -> dict:
    path = np.zeros((steps, 3))
    path[:, 0] = np.arange(steps)
    path[steps // 2:, 2] = offset * np.arange(steps - steps // 2)  # leaves the clear path half-way
    episode = {"policy": "p", "scene": "plain-1", "start": 0, "collided": offset == 0, "start_center": [0, 0, 0],
               "start_quat": [1, 0, 0, 0], "path": {"centers": path.tolist()}}
    return {"config": {"start_set": start_set, "scenes": 1, "starts": 1, "seconds": 4.0}, "episodes": [episode]}


def test_the_gap_is_read_one_second_before_the_blocked_episode_ends():
    report = reaction_report(fake("obstacle-ahead", offset=0.5), fake("training"))["policies"]["p"]
    at = 40 - 1 - BEFORE_END_STEPS  # step 24: 4 steps after the paths part
    assert report["gap_1s_before_end_m"]["mean"] == pytest.approx(0.5 * (at - 20))
    assert report["largest_gap_m"]["mean"] == pytest.approx(0.5 * (at - 20))
    assert report["reacted_share"] == 1.0 and report["collision_blocked"] == 0.0


def test_reports_that_are_not_twins_are_refused_with_the_reason():
    blocked, clear = fake("obstacle-ahead"), fake("training")
    with pytest.raises(ValueError, match="expected an obstacle-ahead or wall-ahead report and a training report"):
        reaction_report(clear, blocked)
    other = copy.deepcopy(clear)
    other["config"]["seconds"] = 5.0
    with pytest.raises(ValueError, match=r"differ in \['seconds'\]"):
        reaction_report(blocked, other)
    moved = copy.deepcopy(clear)
    moved["episodes"][0]["start_center"] = [1, 0, 0]
    with pytest.raises(ValueError, match="policy 'p', scene plain-1, start 0: the two starts differ"):
        reaction_report(blocked, moved)
    missing = copy.deepcopy(clear)
    missing["episodes"][0]["start"] = 1
    with pytest.raises(ValueError, match="start 0: no episode in the training report"):
        reaction_report(blocked, missing)
    stranger = copy.deepcopy(clear)
    stranger["episodes"][0]["policy"] = "q"
    with pytest.raises(ValueError, match="no policy in common"):
        reaction_report(blocked, stranger)
    # a policy flown in one evaluation only is listed, the others paired
    extra = copy.deepcopy(blocked)
    extra["episodes"].append({**extra["episodes"][0], "policy": "only-blocked"})
    report = reaction_report(extra, clear)
    assert set(report["policies"]) == {"p"} and report["unpaired_policies"] == ["only-blocked"]
