"""``pipeline select-checkpoint`` (sim/selection.py): a run's kept checkpoints fly both start
sets on held-out selection scenes and the fewest collisions is chosen (issue 19)."""
from __future__ import annotations

import json

import numpy as np
import pytest

import train.testing
from app.cli import main
from sim.selection import SELECTION_SCENE_OFFSET, selection_lines, selection_report


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    yield from train.testing.one_thread()


def fake_report(start_set: str, collided: dict[str, list[bool]]) -> dict:
    config = {"start_set": start_set, "scenes": 2, "starts": 2, "seconds": 4.0, "scene_offset": 11}
    episodes = [{"policy": p, "scene": i // 2, "start": i % 2, "collided": c, "path": {"centers": path(p)},
                 "start_center": [0.0, 0.0, 0.0], "start_quat": [1.0, 0.0, 0.0, 0.0]}
                for p, hits in collided.items() for i, c in enumerate(hits)]
    return {"config": config, "episodes": episodes}


def path(policy: str) -> list:
    """40 steps: 1 m a step along x for the first second, then ``policy``'s letter's rank
    (a → 1 m, b → 2 m …) a step, climbing 0.5 m a step."""
    speed = "abcd".index(policy) + 1
    steps = [(1.0, 0.0)] * 15 + [(float(speed), 0.5)] * 25
    xs, zs = np.cumsum([0.0] + [s for s, _ in steps]), np.cumsum([0.0] + [z for _, z in steps])
    return [[x, 0.0, z] for x, z in zip(xs, zs)]


def test_the_lowest_mean_of_both_collision_rates_is_chosen_and_ties_go_to_fewer_blocked_then_later():
    blocked = fake_report("obstacle-ahead", {"a": [1, 1, 0, 0], "b": [1, 0, 0, 0], "c": [0, 0, 0, 0], "d": [1, 0, 0, 0]})
    clear = fake_report("training", {"a": [0, 0, 0, 0], "b": [0, 0, 0, 0], "c": [1, 1, 0, 0], "d": [0, 0, 0, 0]})
    report = selection_report(blocked, clear, ["a", "b", "c", "d"])
    rows = {r["candidate"]: r for r in report["candidates"]}
    assert [r["candidate"] for r in report["candidates"]] == ["a", "b", "c", "d"]  # in the given order
    assert rows["a"]["score"] == pytest.approx(25.0) and rows["b"]["score"] == pytest.approx(12.5)
    assert rows["c"]["score"] == pytest.approx(25.0)
    assert rows["c"]["collision_training"]["mean"] == pytest.approx(50.0)
    assert rows["a"]["collision_obstacle_ahead"]["episodes"] == 4
    # b and d tie on both rates: the later one wins; c beats a on fewer blocked collisions
    assert report["chosen"] == "d"
    assert [rows[k]["rank"] for k in "dbca"] == [1, 2, 3, 4]
    assert report["scene_offset"] == 11
    assert rows["a"]["clear_climb_m"] == pytest.approx(12.5)
    assert rows["a"]["clear_speed_ratio"] == pytest.approx(np.hypot(1, 0.5))  # the last second: 1 m on, 0.5 m up
    assert rows["c"]["clear_speed_ratio"] == pytest.approx(np.hypot(3, 0.5))
    assert rows["a"]["reaction"]["reacted_share"] == 0.0  # the same path with and without the block
    assert rows["a"]["clear_mean_motion"] is None  # these paths carry no orientations


def test_reports_that_are_not_twins_or_lack_a_candidate_are_refused():
    blocked = fake_report("obstacle-ahead", {"a": [0, 0, 0, 0]})
    clear = fake_report("training", {"a": [0, 0, 0, 0]})
    with pytest.raises(ValueError, match="start sets"):
        selection_report(clear, blocked, ["a"])
    other = fake_report("training", {"a": [0, 0, 0, 0]})
    other["config"]["scene_offset"] = 0
    with pytest.raises(ValueError, match="scene_offset"):
        selection_report(blocked, other, ["a"])
    with pytest.raises(ValueError, match="'b' was not flown in the obstacle-ahead"):
        selection_report(blocked, clear, ["a", "b"])


@pytest.fixture(scope="module")
def kept_run(tmp_path_factory):
    w = tmp_path_factory.mktemp("select")
    assert main(["synth", "--flights", "4", "--per-scene", "2", "--seconds", "3", "--scene-size", "240",
                 "--jobs", "1", "--no-progress", "--workdir", str(w)]) == 0
    run = w / "run"
    settings = {"backbones": "tiny", "batch_size": 2, "grad_accum": 1, "max_steps": 2, "checkpoint_every": 1,
                "keep_checkpoints": "true", "progress": "false", "data.val_fraction": 0.25,
                "dvgformer.hidden_size": 32, "dvgformer.n_layer": 1, "dvgformer.n_head": 2}
    args = [a for k, v in settings.items() for a in ("--set", f"{k}={v}")]
    assert main(["train", "--dataset", str(w / "dataset"), "--out", str(run), *args]) == 0
    return run


def test_kept_checkpoints_hold_each_steps_weights_without_optimizer_state(kept_run):
    from safetensors.torch import load_file

    kept = sorted(p.name for p in (kept_run / "steps").iterdir())
    assert kept == ["step000001", "step000002"]
    for name in kept:
        assert not (kept_run / "steps" / name / "training.safetensors").exists()
        assert json.loads((kept_run / "steps" / name / "checkpoint.json").read_text())["step"] == int(name[4:])
    last = load_file(kept_run / "steps" / "step000002" / "model.safetensors")
    final = load_file(kept_run / "checkpoint" / "model.safetensors")
    assert all(np.array_equal(last[k].numpy(), final[k].numpy()) for k in final)
    first = load_file(kept_run / "steps" / "step000001" / "model.safetensors")
    assert any(not np.array_equal(first[k].numpy(), final[k].numpy()) for k in final)  # a step later, it moved


def test_select_checkpoint_flies_every_kept_step_on_selection_scenes(kept_run, tmp_path, capsys):
    out = tmp_path / "selection"
    code = main(["select-checkpoint", str(kept_run), "--out", str(out), "--scenes", "2", "--starts", "1",
                 "--seconds", "2", "--kinds", "plain,desert", "--scene-size", "240", "--jobs", "1",
                 "--no-progress", "--dataset", str(kept_run.parent / "dataset"), "--blind-twins", "--walls"])
    report = json.loads((out / "selection.json").read_text())
    assert code == (0 if report["chosen"] else 1)  # a tiny 2-step model may not fly forward at all
    stats = json.loads((kept_run / "steps" / "step000001" / "checkpoint.json").read_text())["normalizer"]
    assert report["forward_floor"] == pytest.approx(0.5 * stats["motion_mean"][2])
    assert [r["candidate"] for r in report["candidates"]] == ["step000001", "step000002"]
    assert report["checkpoints"]["step000001"] == str(kept_run / "steps" / "step000001")
    flown = {s: json.loads((out / s / "report.json").read_text()) for s in ("training", "obstacle-ahead")}
    blind = {s: json.loads((out / "blind" / s / "report.json").read_text()) for s in ("training", "obstacle-ahead")}
    assert blind["training"]["config"]["scene_offset"] == SELECTION_SCENE_OFFSET and report["beats_blind_twin"]
    for start_set, evaluation in flown.items():
        assert evaluation["config"]["scene_offset"] == SELECTION_SCENE_OFFSET
        assert evaluation["config"]["start_set"] == start_set and not evaluation["constant"]
    for row in report["candidates"]:
        for start_set, key in (("training", "collision_training"), ("obstacle-ahead", "collision_obstacle_ahead")):
            hits = [e["collided"] for e in flown[start_set]["episodes"] if e["policy"] == row["candidate"]]
            assert len(hits) == 2 and row[key]["mean"] == pytest.approx(100 * np.mean(hits))
        assert np.isfinite(row["clear_climb_m"]) and 0.0 <= row["reaction"]["reacted_share"] <= 1.0
        assert len(row["clear_mean_motion"]) == 6
        saved = json.loads((out / "reference_l1" / f"{row['candidate']}.json").read_text())
        assert row["l1"]["model"] == saved["model"]["l1"] and row["l1"]["linear"] == saved["linear"]["l1"] > 0
        assert row["l1"]["below_linear"] == (saved["model"]["minus"]["linear"]["interval95"][1] < 0)
        twin = row["blind_twin"]
        assert twin["label"] == row["candidate"] + "-blind"
        for start_set, key in (("training", "collision_training"), ("obstacle-ahead", "collision_obstacle_ahead")):
            hits = [e["collided"] for e in blind[start_set]["episodes"] if e["policy"] == twin["label"]]
            assert len(hits) == 2 and twin[key]["mean"] == pytest.approx(100 * np.mean(hits))
        assert blind["training"]["policy_specs"][twin["label"]] == (
            "constant:" + ",".join(f"{x:.5f}" for x in row["clear_mean_motion"]))
        walls = {w: json.loads((out / w / "wall-ahead" / "report.json").read_text()) for w in (".", "blind")}
        assert {e["policy"] for e in walls["."]["episodes"]} == {"step000001", "step000002", "orbit"}
        ours = [e["passed"] for e in walls["."]["episodes"] if e["policy"] == row["candidate"]]
        assert row["walls"]["passed"]["mean"] == pytest.approx(100 * np.mean(ours))
        assert set(row["walls"]["blind_passed"]) == {"orbit", twin["label"]}
        assert row["eligible"] == (row["clear_mean_motion"][2] >= report["forward_floor"]
                                   and row["angle_to_training_deg"] <= report["max_angle_deg"]
                                   and row["l1"]["below_linear"] and row["score"] < twin["score"]
                                   and row["walls"]["passed"]["mean"] > max(row["walls"]["blind_passed"].values()))
    eligible = [r for r in report["candidates"] if r["eligible"]]
    assert (report["chosen"] is None) == (not eligible)
    if eligible:
        chosen = next(r for r in report["candidates"] if r["candidate"] == report["chosen"])
        assert chosen["score"] == min(r["score"] for r in eligible)
    assert f"chosen: {report['chosen'] or 'none'}" in capsys.readouterr().out


def test_fly_as_flies_every_candidate_in_the_named_form(kept_run, tmp_path, capsys):
    """The candidates fly as ``--fly-as`` says (here ramped foresight): the same episodes as
    ``evaluate --policy LABEL=dvgformer-foresight-ramp:CKPT@0.5`` on the same starts."""
    run = tmp_path / "anticipating"
    settings = {"backbones": "tiny", "batch_size": 2, "grad_accum": 1, "max_steps": 1, "checkpoint_every": 1,
                "keep_checkpoints": "true", "progress": "false", "data.val_fraction": 0.25,
                "dvgformer.hidden_size": 32, "dvgformer.n_layer": 1, "dvgformer.n_head": 2,
                "dvgformer.anticipation_frames": 2}
    args = [a for k, v in settings.items() for a in ("--set", f"{k}={v}")]
    assert main(["train", "--dataset", str(kept_run.parent / "dataset"), "--out", str(run), *args]) == 0
    fly = ["--scenes", "1", "--starts", "1", "--seconds", "2", "--kinds", "plain", "--scene-size", "240",
           "--jobs", "1", "--no-progress"]
    out = tmp_path / "selection"
    code = main(["select-checkpoint", str(run), "--out", str(out), "--fly-as", "dvgformer-foresight-ramp@0.5", *fly])
    report = json.loads((out / "selection.json").read_text())
    assert code == (0 if report["chosen"] else 1)
    folder = str(run / "steps" / "step000001")
    assert report["flown_as"] == {"step000001": f"dvgformer-foresight-ramp:{folder}@0.5"}
    flown = json.loads((out / "obstacle-ahead" / "report.json").read_text())
    spec = flown["policy_specs"]["step000001"]  # reports show paths shortened (public_path)
    assert spec.startswith("dvgformer-foresight-ramp:") and spec.endswith("/steps/step000001@0.5")
    again = tmp_path / "evaluate"
    assert main(["evaluate", "--policy", f"step000001=dvgformer-foresight-ramp:{folder}@0.5", "--no-constant",
                 "--start-set", "obstacle-ahead", "--scene-offset", str(SELECTION_SCENE_OFFSET), "--no-plots",
                 "--out", str(again), *fly]) == 0
    direct = json.loads((again / "report.json").read_text())
    np.testing.assert_allclose(direct["episodes"][0]["path"]["centers"], flown["episodes"][0]["path"]["centers"],
                               atol=1e-6)
    capsys.readouterr()
    # a form that does not fly a checkpoint, or one the candidate cannot fly, is refused before any flight
    for fly_as, candidates, cause in (("orbit", run, "not a checkpoint policy"),
                                      ("dvgformer-foresight-ramp@0.5", kept_run, "anticipation head")):
        refused = tmp_path / f"refused-{fly_as.partition('@')[0]}"
        assert main(["select-checkpoint", str(candidates), "--out", str(refused), "--fly-as", fly_as, *fly]) == 2
        err = capsys.readouterr().err
        assert cause in err and fly_as.partition("@")[0] in err and not refused.exists()


def test_a_folder_without_checkpoints_is_a_clear_error(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["select-checkpoint", str(tmp_path / "empty"), "--out", str(tmp_path / "sel")]) == 2
    err = capsys.readouterr().err
    assert str(tmp_path / "empty") in err and "keep_checkpoints=true" in err
    assert not (tmp_path / "sel").exists()


def test_the_mean_local_motion_is_in_manifest_units_in_the_camera_frame():
    from sim.selection import drift

    # a camera looking along world +x (its z), right = world -y, down = world -z, flying
    # 1 m a step along world +x and rising 0.25 m: non-FPV, 0.5 m per unit
    R = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)  # camera → world, columns x, y, z
    from poses.quaternion import from_matrix

    q = from_matrix(R)
    centers = [[float(i), 0.0, 0.25 * i] for i in range(40)]
    episode = {"path": {"centers": centers, "quats": [list(q)] * 40}}
    out = drift([episode], 0.5)
    np.testing.assert_allclose(out["clear_mean_motion"], [0.0, -0.5, 2.0, 0.0, 0.0, 0.0], atol=1e-6)
    assert out["clear_climb_m"] == pytest.approx(9.75) and out["clear_speed_ratio"] == pytest.approx(1.0)


def test_a_candidate_that_does_not_fly_forward_is_not_eligible():
    """Drifting sideways and up meets no block ahead: fewer collisions, but not a pilot."""
    from poses.quaternion import from_matrix

    q = list(from_matrix(np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)))  # looking along world +x

    def episodes(start_set):
        out = []
        for policy, step, hit in (("ahead", (0.5, 0.0, 0.0), start_set == "obstacle-ahead"),
                                  ("sideways", (0.0, -0.5, 0.2), False)):
            centers = [[step[0] * i, step[1] * i, step[2] * i] for i in range(40)]
            for k in range(2):
                out.append({"policy": policy, "scene": 0, "start": k, "collided": hit,
                            "path": {"centers": centers, "quats": [q] * 40},
                            "start_center": [0.0, 0.0, 0.0], "start_quat": q})
        return out

    config = {"scenes": 1, "starts": 2, "seconds": 2.6, "scene_offset": 11, "fpv": False}
    blocked = {"config": {**config, "start_set": "obstacle-ahead"}, "episodes": episodes("obstacle-ahead")}
    clear = {"config": {**config, "start_set": "training"}, "episodes": episodes("training")}
    rows = {r["candidate"]: r for r in selection_report(blocked, clear, ["ahead", "sideways"])["candidates"]}
    assert rows["sideways"]["rank"] == 1  # without the floor, collisions alone choose it
    report = selection_report(blocked, clear, ["ahead", "sideways"], forward_floor=0.41)
    rows = {r["candidate"]: r for r in report["candidates"]}
    assert rows["ahead"]["clear_mean_motion"][2] == pytest.approx(1.0)  # 0.5 m a step, 0.5 m per unit
    assert rows["sideways"]["clear_mean_motion"][2] == pytest.approx(0.0, abs=1e-9)
    assert report["chosen"] == "ahead" and not rows["sideways"]["eligible"] and rows["sideways"]["rank"] == 2
    no_one = selection_report(blocked, clear, ["sideways"], forward_floor=0.41)
    assert no_one["chosen"] is None
    # a diagonal drifter flies forward enough, but 45° off the training mean's direction
    report = selection_report(blocked, clear, ["ahead", "sideways"], reference_motion=[0.0, 0.0, 1.0])
    rows = {r["candidate"]: r for r in report["candidates"]}
    assert rows["ahead"]["angle_to_training_deg"] == pytest.approx(0.0, abs=1e-6)
    assert rows["sideways"]["angle_to_training_deg"] == pytest.approx(np.degrees(np.arctan2(np.hypot(1, 0.4), 0)))
    assert report["chosen"] == "ahead" and report["max_angle_deg"] == 30.0
    tilted = selection_report(blocked, clear, ["ahead"], reference_motion=[1.0, 0.0, 1.0])  # 45° off
    assert tilted["chosen"] is None


def test_with_validation_l1_a_candidate_must_also_beat_linear_extrapolation():
    """The fewest collisions do not choose a checkpoint whose L1 is no better than linear's."""
    blocked = fake_report("obstacle-ahead", {"a": [True, True, False, False], "b": [True, False, False, False]})
    clear = fake_report("training", {"a": [False] * 4, "b": [False] * 4})

    def l1(model, interval):
        return {"model": {"l1": model, "minus": {"linear": {"difference": model - 0.027, "interval95": interval}}},
                "linear": {"l1": 0.027}}

    scores = {"a": l1(0.026, [-0.0011, -0.0007]), "b": l1(0.028, [0.0005, 0.0015])}
    report = selection_report(blocked, clear, ["a", "b"], l1=scores)
    rows = {r["candidate"]: r for r in report["candidates"]}
    assert report["chosen"] == "a" and report["l1_below_linear"]
    assert rows["b"]["l1"] == {"model": 0.028, "linear": 0.027, "minus_linear": pytest.approx(0.001),
                               "interval95": [0.0005, 0.0015], "below_linear": False}
    assert not rows["b"]["eligible"] and rows["b"]["rank"] == 2 and rows["a"]["l1"]["below_linear"]
    # an interval that touches 0 is not below
    scores["a"] = l1(0.0269, [-0.0003, 0.0001])
    assert selection_report(blocked, clear, ["a", "b"], l1=scores)["chosen"] is None
    assert "val L1 − linear" in "\n".join(selection_lines(report))


def test_kept_steps_scored_on_one_set_up_equal_each_scored_alone(kept_run):
    from app.reference_commands import checkpoint_report, checkpoint_reports

    steps = [str(kept_run / "steps" / s) for s in ("step000001", "step000002")]
    shared = checkpoint_reports(str(kept_run.parent / "dataset"), steps)
    alone = [checkpoint_report(str(kept_run.parent / "dataset"), s) for s in steps]
    assert [r["model"]["l1"] for r in shared] == pytest.approx([r["model"]["l1"] for r in alone], abs=1e-9)
    assert shared[0]["model"]["l1"] != shared[1]["model"]["l1"]  # each its own weights
    assert shared[0]["linear"] == alone[0]["linear"]


def test_with_blind_twins_a_candidate_its_own_mean_motion_beats_is_not_eligible():
    blocked = fake_report("obstacle-ahead", {"a": [True, True, False, False], "b": [True, True, True, False]})
    clear = fake_report("training", {"a": [False] * 4, "b": [False] * 4})
    twins = (fake_report("obstacle-ahead", {"a": [True] * 4, "b": [False] * 4}),
             fake_report("training", {"a": [False] * 4, "b": [False] * 4}))
    for report in twins:  # the twins fly as a-blind, b-blind
        for e in report["episodes"]:
            e["policy"] += "-blind"
    report = selection_report(blocked, clear, ["a", "b"], blind=twins)
    rows = {r["candidate"]: r for r in report["candidates"]}
    assert rows["a"]["blind_twin"]["score"] == pytest.approx(50.0) and rows["a"]["score"] == pytest.approx(25.0)
    assert rows["b"]["blind_twin"]["collision_obstacle_ahead"]["mean"] == 0.0
    assert report["chosen"] == "a" and not rows["b"]["eligible"] and report["beats_blind_twin"]
    twins[0]["config"] = {**twins[0]["config"], "starts": 3}
    with pytest.raises(ValueError, match=r"blind twins' obstacle-ahead evaluation differs .*\['starts'\]"):
        selection_report(blocked, clear, ["a", "b"], blind=twins)


def renamed(report: dict, **names) -> dict:
    for e in report["episodes"]:
        e["policy"] = names.get(e["policy"], e["policy"])
    return report


def test_with_walls_a_candidate_must_pass_more_walls_than_every_blind_row():
    blocked = fake_report("obstacle-ahead", {"a": [False] * 4, "b": [False] * 4})
    clear = fake_report("training", {"a": [False] * 4, "b": [False] * 4})
    walls = renamed(fake_report("wall-ahead", {"a": [False] * 4, "b": [False] * 4, "c": [False] * 4}), c="orbit")
    passed = {"a": [True, True, True, False], "b": [True, False, False, False], "orbit": [True, True, False, False]}
    for e in walls["episodes"]:
        e["passed"] = passed[e["policy"]][2 * e["scene"] + e["start"]]
        e["open_side_turn"] = e["passed"]
    report = selection_report(blocked, clear, ["a", "b"], walls=walls)
    rows = {r["candidate"]: r for r in report["candidates"]}
    assert rows["a"]["walls"]["passed"]["mean"] == pytest.approx(75.0) and rows["a"]["walls"]["passed"]["episodes"] == 4
    assert rows["a"]["walls"]["blind_passed"] == {"orbit": pytest.approx(50.0)}
    assert rows["a"]["eligible"] and not rows["b"]["eligible"] and report["chosen"] == "a"
    assert report["passes_more_walls_than_blind"]
    assert any("walls: passed" in line for line in selection_lines(report))
    # a twin that passes as many walls as the candidate takes its eligibility away
    twins = tuple(renamed(fake_report(s, {"a": [False] * 4, "b": [False] * 4}), a="a-blind", b="b-blind")
                  for s in ("obstacle-ahead", "training", "wall-ahead"))
    for e in twins[2]["episodes"]:
        e["passed"] = e["policy"] == "a-blind" and e["scene"] == 0 or e["start"] == 0
    report = selection_report(blocked, clear, ["a", "b"], blind=twins[:2], walls=walls, blind_walls=twins[2])
    rows = {r["candidate"]: r for r in report["candidates"]}
    assert rows["a"]["walls"]["blind_passed"]["a-blind"] == pytest.approx(75.0)
    assert not rows["a"]["eligible"] and report["chosen"] is None
    with pytest.raises(ValueError, match="expected a wall-ahead report"):
        selection_report(blocked, clear, ["a"], walls=clear)
