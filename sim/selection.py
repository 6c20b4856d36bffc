"""Which checkpoint flies best? Closed-loop selection on held-out scenes (issue 19).

Validation L1 does not rank checkpoints for flying: in docs/TRAINING-RUN.md two
checkpoints of one run, 2 % apart in L1, collide on 2.7 % and 58 % of the clear starts,
and the order flips on ``obstacle-ahead``. So the candidates fly both start sets, clear
(``training``) and blocked (``obstacle-ahead``), and the one with the lowest mean of the
two collision rates is chosen (ties: fewer blocked collisions, then the later candidate).

The selection flies *selection scenes*: evaluation-split scenes after the ones the
reports use (``SELECTION_SCENE_OFFSET``; ``pipeline evaluate`` flies scenes 0–10 by
default), so the chosen checkpoint's reported numbers are not the numbers it was chosen
on. This module reads the two ``pipeline evaluate`` reports; ``pipeline
select-checkpoint`` (app/) flies them.

Beside the rates, two drifts from the clear starts say why a candidate collides: its mean
climb (metres, end minus start altitude) and its speed in the last second over its speed
in the first (training flights hold one speed), and its mean local motion (manifest
units, camera frame: x right, y down, z forward; the training set's mean is ≈ (0, −0.21,
0.82, 0, 0, 0)). A checkpoint that sinks or speeds up hits terrain however well it sees;
one that drifts sideways and up instead of flying where it looks meets little, so it is
not eligible (``FORWARD_SHARE``, ``MAX_ANGLE_DEG``). And ``pipeline reaction``'s
measures of the same twin evaluations (the path gap with and without the block, the share that reacted) say
whether a low blocked rate comes from seeing the block or from flying over everything: a
collision rate alone rewards a checkpoint that climbs away blind.

With ``walls`` the candidates also fly ``wall-ahead`` (a wall too tall to climb, open at
one end, left or right at random) beside ``WALL_BLIND``, and, with blind twins, their
twins too: a candidate is then eligible only if it passes more walls than each of them.
On ``obstacle-ahead`` a steady blind turn passes half the blocks; past a wall no blind
policy gets on more than about a third of the starts (docs/SIMULATOR.md).
"""
from __future__ import annotations

import numpy as np

from poses.path import motions
from sim.env import METRES_PER_UNIT
from sim.evaluate import bootstrap_ci
from sim.reaction import SAME_RUN, check_twins, reaction_report

FORWARD_SHARE = 0.5
"""A candidate must fly forward (local v_z) at least this share of its training set's mean
forward motion from the clear starts to be chosen: one that drifts sideways and up meets
no block ahead, and its own mean motion flown blind does better (docs/TRAINING-RUN.md)."""
MAX_ANGLE_DEG = 30.0
"""Nor may its mean local velocity point further than this from the training set's mean
one: a checkpoint drifting 45° sideways passes the block ahead, and so does its mean
motion flown blind, better (docs/TRAINING-RUN.md)."""
WALL_BLIND = ("orbit",)
"""Blind policies a wall-ahead selection flies beside the candidates (the best blind
passer of docs/SIMULATOR.md's sweep after the twins' own yaw)."""
SECOND = 15
"""Steps in one second at 15 fps (the drift's speed windows)."""

SELECTION_SCENE_OFFSET = 11
"""First selection scene: the default report flies eval scenes 0–10 (one of each kind)."""


def blind_twin(label: str) -> str:
    """The label of ``label``'s own clear-start mean motion, flown blind (``constant:``)."""
    return f"{label}-blind"


def selection_report(blocked: dict, clear: dict, candidates: list[str], forward_floor: float | None = None,
                     reference_motion=None, l1: dict | None = None, blind: tuple[dict, dict] | None = None,
                     walls: dict | None = None, blind_walls: dict | None = None) -> dict:
    """Rank ``candidates`` (policy labels of both reports, in step order) by the mean of their
    collision rates on ``blocked`` (obstacle-ahead) and ``clear`` (training) starts.
    ``forward_floor``: a candidate whose mean forward motion from the clear starts (local
    v_z, manifest units) is below it is not eligible and ranks after every eligible one;
    nor is one whose mean local velocity points more than ``MAX_ANGLE_DEG`` away from
    ``reference_motion``'s (the training set's mean motion). ``l1``: per candidate, its
    ``pipeline reference-l1 --checkpoint`` report; then only a candidate whose validation L1
    is below linear extrapolation's, the paired interval excluding 0, is eligible (the
    offline target beside the closed-loop ones). ``blind``: the (obstacle-ahead, training)
    reports of each candidate's blind twin (``blind_twin``: its mean motion from the clear
    starts, flown as ``constant:``, on the same starts); then a candidate is eligible only
    if its score is below its twin's: what the checkpoint does, flying blind, must not do
    better than the checkpoint. ``walls``: the candidates' ``wall-ahead`` report, with the
    ``WALL_BLIND`` rows (and ``blind_walls``, their twins' on the same starts); then a
    candidate is eligible only if it passes more walls than every one of those."""
    check_twins(blocked, clear)
    for report in (walls, blind_walls):
        if report is None:
            continue
        if report["config"].get("start_set") != "wall-ahead":
            raise ValueError(f"expected a wall-ahead report, got start set {report['config'].get('start_set')!r}")
        differ = [k for k in SAME_RUN if report["config"].get(k) != blocked["config"].get(k)]
        if differ:
            raise ValueError(f"the wall-ahead evaluation differs from the candidates' in {differ}: not the same starts")
    if blind is not None:
        for ours, theirs in zip((blocked, clear), blind):
            differ = [k for k in (*SAME_RUN, "start_set") if ours["config"].get(k) != theirs["config"].get(k)]
            if differ:
                raise ValueError(f"the blind twins' {ours['config'].get('start_set')} evaluation differs from the "
                                 f"candidates' in {differ}: not the same starts")
    rows = []
    for order, label in enumerate(candidates):
        rates, score = collision_rates(blocked, clear, label)
        rows.append({"candidate": label, "collision_obstacle_ahead": rates["obstacle_ahead"],
                     "collision_training": rates["training"], "score": score, "order": order,
                     **drift([e for e in clear["episodes"] if e["policy"] == label],
                             METRES_PER_UNIT[bool(clear["config"].get("fpv"))])})
    reaction = reaction_report(blocked, clear)["policies"]
    for row in rows:
        r = reaction[row["candidate"]]
        row["reaction"] = {"gap_1s_before_end_m": r["gap_1s_before_end_m"]["mean"], "reacted_share": r["reacted_share"]}
        motion = row["clear_mean_motion"]
        row["angle_to_training_deg"] = angle_deg(motion, reference_motion)
        row["eligible"] = ((forward_floor is None or (motion is not None and motion[2] >= forward_floor))
                           and (reference_motion is None or (row["angle_to_training_deg"] is not None
                                                             and row["angle_to_training_deg"] <= MAX_ANGLE_DEG)))
        if l1 is not None:
            row["l1"] = l1_against_linear(l1[row["candidate"]])
            row["eligible"] = row["eligible"] and row["l1"]["below_linear"]
        if blind is not None:
            twin = blind_twin(row["candidate"])
            if any(e["policy"] == twin for e in blind[0]["episodes"]):
                rates, score = collision_rates(*blind, twin)
                row["blind_twin"] = {"label": twin, "collision_obstacle_ahead": rates["obstacle_ahead"],
                                     "collision_training": rates["training"], "score": score}
            else:  # a candidate without a mean motion (no orientations in its paths) has no twin
                row["blind_twin"] = None
            row["eligible"] = row["eligible"] and row["blind_twin"] is not None and row["score"] < row["blind_twin"]["score"]
        if walls is not None:
            ours = wall_rates(walls, row["candidate"])
            if ours is None:
                raise ValueError(f"candidate {row['candidate']!r} was not flown in the wall-ahead evaluation")
            bars = {name: wall_rates(walls, name) for name in WALL_BLIND}
            if blind_walls is not None and row.get("blind_twin"):
                bars[row["blind_twin"]["label"]] = wall_rates(blind_walls, row["blind_twin"]["label"])
            bars = {name: rates["passed"]["mean"] for name, rates in bars.items() if rates is not None}
            row["walls"] = {**ours, "blind_passed": bars}
            row["eligible"] = row["eligible"] and bool(bars) and ours["passed"]["mean"] > max(bars.values())
    ranked = sorted(rows, key=lambda r: (not r["eligible"], r["score"], r["collision_obstacle_ahead"]["mean"],
                                         -r["order"]))
    for rank, row in enumerate(ranked, 1):
        row["rank"] = rank
        del row["order"]
    config = blocked["config"]
    return {"chosen": ranked[0]["candidate"] if ranked[0]["eligible"] else None,
            "score": "mean of the two collision rates, %", "forward_floor": forward_floor,
            "max_angle_deg": MAX_ANGLE_DEG if reference_motion is not None else None,
            "l1_below_linear": l1 is not None, "beats_blind_twin": blind is not None,
            "passes_more_walls_than_blind": walls is not None,
            "scene_offset": config.get("scene_offset", 0), "scenes": config.get("scenes"),
            "starts": config.get("starts"), "seconds": config.get("seconds"),
            "candidates": rows}  # in the given order, each with its rank


def collision_rates(blocked: dict, clear: dict, label: str) -> tuple[dict, float]:
    """``label``'s collision rate on each start set (%, with its bootstrap interval) and the
    score, their mean."""
    rates = {}
    for name, report in (("obstacle_ahead", blocked), ("training", clear)):
        hits = [float(e["collided"]) * 100 for e in report["episodes"] if e["policy"] == label]
        if not hits:
            raise ValueError(f"candidate {label!r} was not flown in the {name.replace('_', '-')} evaluation")
        rates[name] = dict(zip(("mean", "low", "high"), bootstrap_ci(hits)), episodes=len(hits))
    return rates, (rates["obstacle_ahead"]["mean"] + rates["training"]["mean"]) / 2


def wall_rates(walls: dict, label: str) -> dict | None:
    """``label``'s share of ``wall-ahead`` starts on which it passed the wall, and the share
    on which it ended on the wall's open side (%, with bootstrap intervals); None if it was
    not flown there."""
    episodes = [e for e in walls["episodes"] if e["policy"] == label]
    if not episodes:
        return None
    passed = [100.0 * bool(e["passed"]) for e in episodes]
    side = [100.0 * bool(e.get("open_side_turn")) for e in episodes]
    return {"passed": dict(zip(("mean", "low", "high"), bootstrap_ci(passed)), episodes=len(episodes)),
            "open_side": dict(zip(("mean", "low", "high"), bootstrap_ci(side)))}


def l1_against_linear(report: dict) -> dict:
    """A candidate's validation L1, linear extrapolation's on the same windows, and their
    paired difference (model − linear) with its 95 % interval, from its reference-l1 report."""
    minus = report["model"]["minus"]["linear"]
    return {"model": report["model"]["l1"], "linear": report["linear"]["l1"], "minus_linear": minus["difference"],
            "interval95": minus["interval95"], "below_linear": minus["interval95"][1] < 0}


def angle_deg(motion, reference) -> float | None:
    """Angle (degrees) between two motions' velocities (their first three components)."""
    if motion is None or reference is None:
        return None
    a, b = np.asarray(motion[:3], float), np.asarray(reference[:3], float)
    norm = np.linalg.norm(a) * np.linalg.norm(b)
    return float(np.degrees(np.arccos(np.clip(a @ b / norm, -1, 1)))) if norm > 0 else None


def drift(episodes: list[dict], metres_per_unit: float) -> dict:
    """Mean climb (m), mean last-second / first-second speed and mean local motion (v, ω
    per step, manifest units) of ``episodes``' paths."""
    climb, ratio, local = [], [], []
    for e in episodes:
        path = np.asarray(e["path"]["centers"], float)
        steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
        climb.append(path[-1, 2] - path[0, 2])
        if len(steps) >= 2 * SECOND and steps[:SECOND].mean() > 0:
            ratio.append(steps[-SECOND:].mean() / steps[:SECOND].mean())
        if "quats" in e["path"] and len(path) > 1:
            v, w = motions(path / metres_per_unit, np.asarray(e["path"]["quats"], float))
            local.append(np.concatenate([v, w], 1))
    return {"clear_climb_m": float(np.mean(climb)),
            "clear_speed_ratio": float(np.mean(ratio)) if ratio else None,
            "clear_mean_motion": np.concatenate(local).mean(0).round(5).tolist() if local else None}


def selection_lines(report: dict) -> list[str]:
    def cell(c: dict) -> str:
        return f"{c['mean']:.1f} [{c['low']:.1f}, {c['high']:.1f}]"

    floor = report.get("forward_floor")
    lines = [f"selection scenes {report['scene_offset']}–{report['scene_offset'] + report['scenes'] - 1}, "
             f"{report['starts']} starts each, {report['seconds']:g} s"
             + ("" if floor is None else f"; eligible: mean forward motion ≥ {floor:.2f} from the clear starts")
             + ("" if report.get("max_angle_deg") is None
                else f", mean velocity within {report['max_angle_deg']:g}° of the training set's")
             + (", validation L1 below linear extrapolation's (interval excluding 0)"
                if report.get("l1_below_linear") else "")
             + (", a score below its blind twin's (its own mean motion, flown blind)"
                if report.get("beats_blind_twin") else "")
             + (", more walls passed than every blind row" if report.get("passes_more_walls_than_blind") else ""),
             "| candidate | collision, training % | collision, obstacle-ahead % | score | rank | "
             "clear: climb, m | clear: speed last / first s | clear: mean v (x, y, z) | reacted to the block | "
             "val L1 − linear | blind twin: training %, obstacle-ahead %, score | "
             "walls: passed %, open side %; blind rows passed % |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in report["candidates"]:
        mark = " ←" if r["candidate"] == report["chosen"] else ("" if r["eligible"] else " (not eligible)")
        lines.append(f"| {r['candidate']}{mark} | {cell(r['collision_training'])} | "
                     f"{cell(r['collision_obstacle_ahead'])} | {r['score']:.1f} | {r['rank']} | "
                     f"{r['clear_climb_m']:+.1f} | "
                     + ("–" if r["clear_speed_ratio"] is None else f"{r['clear_speed_ratio']:.2f}") + " | "
                     + ("–" if r["clear_mean_motion"] is None
                        else "(" + ", ".join(f"{x:+.2f}" for x in r["clear_mean_motion"][:3]) + ")")
                     + f" | {r['reaction']['reacted_share']:.0%} | "
                     + ("–" if "l1" not in r else f"{r['l1']['minus_linear']:+.5f} [{r['l1']['interval95'][0]:+.5f}, "
                                                 f"{r['l1']['interval95'][1]:+.5f}]") + " | "
                     + ("–" if not r.get("blind_twin") else
                        f"{r['blind_twin']['collision_training']['mean']:.1f}, "
                        f"{r['blind_twin']['collision_obstacle_ahead']['mean']:.1f}, {r['blind_twin']['score']:.1f}")
                     + " | " + ("–" if not r.get("walls") else
                                f"{cell(r['walls']['passed'])}, {r['walls']['open_side']['mean']:.1f}; "
                                + ", ".join(f"{k} {v:.1f}" for k, v in r["walls"]["blind_passed"].items()))
                     + " |")
    return lines
