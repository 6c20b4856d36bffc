"""Does a policy react to the block in front of it? (issue 19)

A collision rate cannot tell a policy that sees the block and turns too late from one
that never saw it, nor a miss from a lucky drift. ``obstacle-ahead`` start k is the
``training`` start k with a block placed ahead (``sim.starts``), so one evaluation of
each set, with the same policies, scenes, starts and length, pairs every blocked episode
with its clear twin: the same drone from the same pose, the block the only difference.
A policy that flies the same path with and without the block did not react to it,
whatever its collision rate.

Per policy, over the pairs: the gap between the two paths (metres, same step) 1 s before
the blocked episode ends (at its collision, or at the end of the flight) and the largest
gap up to then, each with a bootstrap interval of the mean; the share of pairs whose gap
1 s before the end is at least ``REACTED_M``; and, for scale, the collision rates of
both. A blind policy (``straight``, ``constant``) gives exactly 0. A policy flown in only one
of the two evaluations is listed (``unpaired_policies``), not paired.

    pipeline reaction BLOCKED/report.json CLEAR/report.json [--out reaction.json]
"""
from __future__ import annotations

import numpy as np

from sim.evaluate import bootstrap_ci

BEFORE_END_STEPS = 15
"""1 s at 15 fps: where the gap is read, before the blocked episode's contact."""
REACTED_M = 1.0
"""A gap of this much 1 s before the end counts as a reaction (the clearance the
synthetic flights' planner keeps is 2 m)."""
SAME_RUN = ("scenes", "starts", "seconds", "kinds", "scene_offset", "fpv", "resolution", "scene", "start")
"""The config entries both reports must share for their episodes to be twins."""


def check_twins(blocked: dict, clear: dict) -> None:
    """Refuse two reports whose episodes are not twins (``blocked`` on obstacle-ahead,
    ``clear`` on training, every other setting the same), naming what differs."""
    sets = (blocked["config"].get("start_set"), clear["config"].get("start_set"))
    if sets[0] not in ("obstacle-ahead", "wall-ahead") or sets[1] != "training":
        raise ValueError(f"expected an obstacle-ahead or wall-ahead report and a training report, got start sets {sets}")
    differ = [k for k in SAME_RUN if blocked["config"].get(k) != clear["config"].get(k)]
    if differ:
        raise ValueError(f"the two evaluations differ in {differ}: their starts are not twins")


def reaction_report(blocked: dict, clear: dict) -> dict:
    """The per-policy reaction of two ``pipeline evaluate`` reports (``report.json``):
    ``blocked`` on ``obstacle-ahead``, ``clear`` on ``training``, same runs otherwise."""
    check_twins(blocked, clear)
    twins = {(e["policy"], e["scene"], e["start"]): e for e in clear["episodes"]}
    both = {e["policy"] for e in blocked["episodes"]} & {e["policy"] for e in clear["episodes"]}
    if not both:
        raise ValueError("the two reports have no policy in common")
    per_policy: dict[str, list] = {}
    for e in blocked["episodes"]:
        if e["policy"] not in both:  # flown in one evaluation only: listed, not paired
            continue
        key = (e["policy"], e["scene"], e["start"])
        twin = twins.get(key)
        if twin is None:
            raise ValueError(f"policy {key[0]!r}, scene {key[1]}, start {key[2]}: no episode in the training report")
        if not np.allclose(e["start_center"], twin["start_center"]) or not np.allclose(e["start_quat"], twin["start_quat"]):
            raise ValueError(f"policy {key[0]!r}, scene {key[1]}, start {key[2]}: the two starts differ")
        a, b = np.asarray(e["path"]["centers"], float), np.asarray(twin["path"]["centers"], float)
        n = min(len(a), len(b))
        gap = np.linalg.norm(a[:n] - b[:n], axis=1)
        at = max(0, n - 1 - BEFORE_END_STEPS)
        per_policy.setdefault(e["policy"], []).append(
            {"gap_m": float(gap[at]), "max_gap_m": float(gap[:at + 1].max()),
             "blocked_collided": bool(e["collided"]), "clear_collided": bool(twin["collided"])})
    out = {}
    for policy, pairs in per_policy.items():
        gap = np.array([p["gap_m"] for p in pairs])
        largest = np.array([p["max_gap_m"] for p in pairs])
        out[policy] = {
            "pairs": len(pairs),
            "gap_1s_before_end_m": dict(zip(("mean", "low", "high"), bootstrap_ci(gap))),
            "gap_1s_before_end_median_m": float(np.median(gap)),
            "largest_gap_m": dict(zip(("mean", "low", "high"), bootstrap_ci(largest))),
            "reacted_share": float(np.mean(gap >= REACTED_M)),
            "collision_blocked": float(np.mean([p["blocked_collided"] for p in pairs])),
            "collision_clear": float(np.mean([p["clear_collided"] for p in pairs])),
        }
    only = sorted({e["policy"] for e in blocked["episodes"] + clear["episodes"]} - both)
    return {"before_end_steps": BEFORE_END_STEPS, "reacted_m": REACTED_M, "policies": out, "unpaired_policies": only}


def summary_lines(report: dict) -> list[str]:
    lines = ["| policy | pairs | gap 1 s before the end, m (mean [95 %]) | median | largest gap, m | "
             f"reacted (≥ {report['reacted_m']:g} m) | collision with / without the block |",
             "|---|---|---|---|---|---|---|"]
    for policy, r in report["policies"].items():
        g, big = r["gap_1s_before_end_m"], r["largest_gap_m"]
        lines.append(f"| {policy} | {r['pairs']} | {g['mean']:.2f} [{g['low']:.2f}, {g['high']:.2f}] | "
                     f"{r['gap_1s_before_end_median_m']:.2f} | {big['mean']:.2f} | {r['reacted_share']:.0%} | "
                     f"{r['collision_blocked']:.0%} / {r['collision_clear']:.0%} |")
    return lines
