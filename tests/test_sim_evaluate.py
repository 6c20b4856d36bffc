"""Evaluation: metrics, the policy registry, and ``pipeline evaluate`` end to end (sim/evaluate.py)."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import trimesh

from poses.path import integrate
from sim.env import DroneEnv, EnvConfig, pose_from_angles
from sim.evaluate import (
    OMEGA_FLOOR_RAD_PER_STEP, POLICIES, bootstrap_ci, make_policy, register_policy, run_episode,
    smoothness, summarize,
)
from sim.heuristics import OrbitPolicy, StraightPolicy
from sim.policy import Policy
from sim.scenes import BUILDING, Scene


def path_from(v, w):
    return integrate(np.zeros(3), np.array([1.0, 0, 0, 0]), np.asarray(v, float), np.asarray(w, float))


def test_smoothness_is_zero_for_steady_motion_and_the_max_relative_jump_otherwise():
    n = 30
    centers, quats = path_from(np.tile([0.1, 0, 0.5], (n, 1)), np.tile([0, 0.02, 0], (n, 1)))
    assert smoothness(centers, quats) == pytest.approx((0.0, 0.0), abs=1e-9)
    v = np.tile([0.0, 0, 0.5], (n, 1))
    v[10:, 2] = 0.55  # one jump of 0.05 m/step
    w = np.zeros((n, 3))
    w[20:, 1] = 0.03  # one jump of 0.03 rad/step
    dv, dw = smoothness(*path_from(v, w))
    assert dv == pytest.approx(0.05 / np.linalg.norm(v, axis=1).mean(), rel=1e-6)
    assert dw == pytest.approx(0.03 / max(0.03 * 10 / n, OMEGA_FLOOR_RAD_PER_STEP), rel=1e-6)
    # a nearly straight path: the 1°/s floor keeps Δω finite and meaningful
    w = np.zeros((n, 3))
    w[5, 0] = 1e-5
    assert smoothness(*path_from(np.tile([0, 0, 0.5], (n, 1)), w))[1] == pytest.approx(1e-5 / OMEGA_FLOOR_RAD_PER_STEP)
    assert all(math.isnan(x) for x in smoothness(np.zeros((2, 3)), np.tile([1.0, 0, 0, 0], (2, 1))))


def test_bootstrap_interval_brackets_the_mean():
    values = np.r_[np.ones(30), np.zeros(70)]
    mean, lo, hi = bootstrap_ci(values, 2000, seed=1)
    assert mean == pytest.approx(0.3) and lo < 0.3 < hi and 0.15 < lo and hi < 0.45
    assert bootstrap_ci([2.0, 2.0, 2.0]) == (2.0, 2.0, 2.0)
    assert all(math.isnan(x) for x in bootstrap_ci([float("nan")]))


class Hover:
    """A policy defined outside sim/: registered by name, like a learned one would be."""

    def reset(self, observation, fpv=None):
        self.frames = 0

    def select_action(self, observation):
        self.frames += 1
        return np.zeros((5, 6))


def hover_factory(arg):
    return Hover()


def test_registry_maps_names_and_arguments_to_policies():
    assert isinstance(make_policy("straight"), StraightPolicy)
    assert make_policy("straight:1.5").speed == 1.5
    assert make_policy("orbit:25").radius == 25.0
    with pytest.raises(KeyError, match="registered"):
        make_policy("dvgformer-typo")
    register_policy("hover", hover_factory)
    try:
        assert isinstance(make_policy("hover"), Policy)
    finally:
        POLICIES.pop("hover")
    for spec in ("straight", "orbit"):
        assert isinstance(make_policy(spec), Policy)


def wall_scene(distance: float) -> Scene:
    box = trimesh.creation.box((1.0, 40.0, 40.0))
    box.apply_translation([distance + 0.5, 0, 0])
    V = np.asarray(box.vertices, np.float32)
    return Scene("wall", 0, V, np.asarray(box.faces, np.int32), np.full_like(V, 0.6),
                 np.full(len(box.faces), BUILDING, np.uint8), 40.0)


def test_episode_record_of_a_crash():
    env = DroneEnv(EnvConfig(seconds=3.0, resolution="168x294"))
    record = run_episode(env, StraightPolicy(), wall_scene(7.45), 0, pose=pose_from_angles([0, 0, 0], 0, 0))
    # 0.5 m per step: step 15 (7.0 → 7.5 m) touches at 7.15 m (the wall minus the radius)
    assert record["collided"] and record["collision_step"] == 15
    assert record["distance_m"] == pytest.approx(7.15, abs=2e-3)
    assert record["flight_time_s"] == pytest.approx(14.3 / 15, abs=1e-3)
    assert record["dv"] == pytest.approx(0.0, abs=1e-9)
    free = run_episode(env, OrbitPolicy(), wall_scene(30.0), 0, pose=pose_from_angles([0, 0, 0], 0, 0))
    assert not free["collided"] and free["flight_time_s"] == pytest.approx(3.0)
    assert free["distance_m"] == pytest.approx(45 * 0.5, rel=1e-6)


def test_summary_pairs_episodes_by_start():
    records = []
    for k in range(10):
        for policy, crashed in (("a", k < 6), ("b", k < 2)):
            records.append({"policy": policy, "scene": "forest-1000005", "kind": "forest", "start": k,
                            "collided": crashed, "dv": 0.01, "dw": 0.1, "flight_time_s": 10.0,
                            "distance_m": 75.0, "episode_s": 1.0})
    summary = summarize(records, 500)
    assert summary["policies"]["a"]["collided"]["mean"] == pytest.approx(60.0)
    assert summary["policies"]["b"]["collided"]["mean"] == pytest.approx(20.0)
    paired = summary["paired"]["b"]
    assert paired["against"] == "a" and paired["pairs"] == 10
    assert paired["collision_difference"]["mean"] == pytest.approx(-40.0)
    assert summary["by_kind"]["a"] == {"forest": 60.0}


def test_pipeline_evaluate_flies_the_same_starts_for_every_policy(tmp_path):
    from app.cli import main

    out = tmp_path / "report"
    rc = main(["evaluate", "--policy", "straight,orbit", "--scenes", "2", "--starts", "2", "--seconds", "2",
               "--out", str(out), "--scene-size", "120", "--kinds", "forest,city", "--resolution", "168x294",
               "--jobs", "2", "--no-progress", "--video"])
    assert rc == 0
    report = json.loads((out / "report.json").read_text())
    episodes = report["episodes"]
    # every report has the constant row (the training set's mean motion) beside the asked-for policies
    assert len(episodes) == 12 and {e["policy"] for e in episodes} == {"straight", "orbit", "constant"}
    by_start = {}
    for e in episodes:
        by_start.setdefault((e["scene"], e["start"]), []).append(e)
    assert len(by_start) == 4 and {e["kind"] for e in episodes} == {"forest", "city"}
    for flown in by_start.values():
        assert all(e["start_center"] == flown[0]["start_center"] and e["start_quat"] == flown[0]["start_quat"]
                   for e in flown)
    for e in episodes:
        assert (out / e["plot"]).is_file() and (out / e["video"]).stat().st_size > 1000
        assert 0 < e["flight_time_s"] <= 2.0 and e["distance_m"] > 0
    table = (out / "report.md").read_text()
    assert "| straight | 4 |" in table and "| orbit | 4 |" in table and "DVGFormer (paper)" in table
    summary = report["summary"]["policies"]["straight"]["collided"]
    assert summary["low"] <= summary["mean"] <= summary["high"]
    assert main(["evaluate", "--policy", "nonsense", "--out", str(out)]) == 2


TIMINGS = {"episode_s", "episode_cpu_s", "policy_s", "scene_load_s"}
"""Per-episode fields that measure the run, not the flight: they differ between any two runs."""


def test_pipeline_evaluate_on_a_dask_cluster_flies_the_same_episodes_as_joblib(tmp_path):
    """6 episodes (2 scenes × 1 start × straight, orbit, constant) on a real dask.distributed scheduler with
    2 worker processes on 127.0.0.1, against the joblib run: the same records, bit for bit."""
    import sys

    from distributed import Client, LocalCluster

    from app.cli import main

    args = ["evaluate", "--policy", "straight,orbit", "--scenes", "2", "--starts", "1", "--seconds", "2",
            "--scene-size", "120", "--kinds", "forest,city", "--resolution", "168x294", "--no-progress"]
    assert main(args + ["--out", str(tmp_path / "joblib"), "--jobs", "2"]) == 0
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster, Client(cluster) as client:
        address = cluster.scheduler_address
        assert main(args + ["--out", str(tmp_path / "dask"), "--executor", "dask", "--scheduler", address]) == 0
        # the episodes ran in the cluster's workers: between them they built both scenes
        built = client.run(lambda: [f"{k[0]}-{k[1]}" for k in getattr(sys.modules.get("sim.env"), "_WORLDS", {})])
    local, dask = (json.loads((tmp_path / name / "report.json").read_text()) for name in ("joblib", "dask"))
    assert {s for scenes in built.values() for s in scenes} == {e["scene"] for e in local["episodes"]}
    assert len(local["episodes"]) == len(dask["episodes"]) == 6  # straight, orbit, constant

    def flights(report):
        return [{k: v for k, v in e.items() if k not in TIMINGS} for e in report["episodes"]]

    assert flights(dask) == flights(local)
    for name, report in (("joblib", local), ("dask", dask)):  # the workers draw the per-start plots
        assert all((tmp_path / name / e["plot"]).is_file() for e in report["episodes"])
    for policy, stats in local["summary"]["policies"].items():
        assert {k: v for k, v in dask["summary"]["policies"][policy].items() if k != "episode_s"} == \
               {k: v for k, v in stats.items() if k != "episode_s"}
    assert dask["timing"]["executor"] == {"kind": "dask", "scheduler": address, "workers": 2}
    assert "executor" not in local["timing"]  # a joblib run's report is as it was
    assert f"2 Dask worker(s) ({address})" in (tmp_path / "dask" / "report.md").read_text()
    assert main(args + ["--out", str(tmp_path / "x"), "--scheduler", address]) == 2  # needs --executor dask
