"""SfM cost and accuracy per motion type: ``fast``, ``paper`` and the default ladder in one run.

Clips: rendered stress clips with exact true poses (``sim.stress``: pans, orbit, hover,
forward flights, FPV roll, water, snow; cached under bench/cache/) and the shipped real
clip (``../shared/data/real_drone/shaky_hills.mp4``: no truth, so only what registered,
which rung, what it cost). Every (clip, preset) runs through the real pipeline up to the
sfm stage in its own workdir; CPU-seconds are this process's plus its children's
(getrusage), so decoding, keyframe tracking, every COLMAP child and every rung count.

Per row: status, rung, registered fraction, the share of 15-fps frames interpolated (not
measured: ``interpolated_share``) and the frames mapped / localised in the map, translation
ATE (% of path, Sim(3)-aligned), the relative pose error at one 15-fps step (RPE,
``step_errors``: rotation error per step, the step's translation error relative to its
length and its direction error), the |Δv| distribution per step over the mean speed
(``delta_v_distribution``: near 0 where interpolated), the observability verdict
(``translation_observable``, when the sfm rows have it), whole-item CPU-s and the CPU-s of
localisation. ATE cannot see interpolation: linear interpolation between close keyframes
keeps positions right while each step's motion is wrong; the RPE does.
Summary: per preset, clips reconstructed and not suspect; per ladder rung, the clips it
was tried on and reconstructed; whether the ladder covers the union of fast and paper;
per kind and preset, whole-item CPU-s and paper's CPU over fast's and the ladder's
(``per_kind``, with the worst clip's RPE and interpolated share); issue 12's target on the
forward flights (``targets_1080p``: CPU >= 10x below paper's with ATE <= 1.5x paper's, for
fast and the ladder); issue 21's (``targets_rpe``: the ladder's per-step errors within
1.25x of paper's over the steps both measured, at most 5 % of the frames interpolated). The file also records
the command line, the run's wall time and stages/sfm.py's sha256.

``--decode``: the cost of getting the 15-fps frames of a 1080p clip to 360p the old way
(every frame decoded, full-size RGB, cv2.resize) and the new (frames no tick needs not
decoded, one swscale call per frame).

The run documented in README "SfM presets" (a few clips; CPU is scarce)::

    python bench/sfm.py --kinds pan60,orbit,forward10,hover,fpv_roll --seconds 4 --size 360x640 \\
        --presets fast,keyframes,paper,ladder --decode

Issue 12's 1080p measurement (bench/results/sfm-1080p.json)::

    nice -n 5 python bench/sfm.py --kinds forward5,forward10,forward20,pan60,orbit --seconds 5 --fps 30 \\
        --size 1080x1920 --presets fast,paper,ladder --no-real --threads 1 --out bench/results/sfm-1080p.json

The full run (every stress kind at 1080p; hours of CPU on 2 cores, paper alone minutes per clip)::

    python bench/sfm.py --kinds all --seconds 5 --size 1080x1920 --decode

Writes bench/results/sfm.json (or ``--out``).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from pipeline.config import RunConfig  # noqa: E402
from pipeline.runner import Pipeline  # noqa: E402
from stages import default_stages  # noqa: E402

REAL_CLIP = ROOT.parent / "shared" / "data" / "real_drone" / "shaky_hills.mp4"


def cpu_seconds() -> float:
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def step_errors(trajectory_path: str, truth: dict, scale: float) -> dict:
    """Relative pose error at one 15-fps step (RPE) against the truth, over the steps whose
    two frames both have a pose (registered or interpolated): the rotation error (degrees
    between the estimated and the true rotation from one frame to the next); and the
    translation of the step, in the first frame's camera axes (so the world frame does
    not matter) and scaled by the path's Sim(3) ``scale``: its error relative to the true
    step length and its direction error (degrees). Steps shorter than 1 mm are left out
    of the translation numbers (hovers); pans' translation is unobservable anyway."""
    from poses.io import read_trajectory_table
    from poses.quaternion import camera_from_colmap, to_matrix

    table = read_trajectory_table(trajectory_path)
    frames = {f["frame"]: f for f in truth["frames"]}
    rot, rel, direction = [], [], []
    by_step = {}  # the step's first video frame -> [rotation, relative translation, direction]
    for k in range(len(table["t"]) - 1):
        a, b = int(table["video_frame"][k]), int(table["video_frame"][k + 1])
        if not (table["has_pose"][k] and table["has_pose"][k + 1] and a in frames and b in frames):
            continue
        est = to_matrix(table["quats"][[k, k + 1]])
        true_c, q_true = camera_from_colmap([frames[a]["qvec"], frames[b]["qvec"]],
                                            [frames[a]["tvec"], frames[b]["tvec"]])
        true = to_matrix(q_true)
        delta = (est[0].T @ est[1]).T @ (true[0].T @ true[1])
        rot.append(np.degrees(np.arccos(np.clip((np.trace(delta) - 1) / 2, -1, 1))))
        by_step[str(a)] = [round(float(rot[-1]), 4), None, None]
        step_true = true[0].T @ (true_c[1] - true_c[0])
        step_est = scale * (est[0].T @ (table["centers"][k + 1] - table["centers"][k]))
        length = np.linalg.norm(step_true)
        if length > 1e-3:
            rel.append(np.linalg.norm(step_est - step_true) / length)
            cos = step_est @ step_true / max(np.linalg.norm(step_est) * length, 1e-12)
            direction.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
            by_step[str(a)][1:] = [round(float(rel[-1]), 4), round(float(direction[-1]), 4)]

    def stat(values, fn):
        return round(float(fn(values)), 4) if values else None

    return {"rot_err_deg_per_step": stat(rot, np.mean), "rot_err_deg_per_step_median": stat(rot, np.median),
            "rot_err_deg_per_step_max": stat(rot, np.max),
            "rpe_trans_rel_mean": stat(rel, np.mean), "rpe_trans_rel_median": stat(rel, np.median),
            "rpe_dir_deg_mean": stat(direction, np.mean), "rpe_dir_deg_median": stat(direction, np.median),
            "rpe_steps": len(rot), "rpe_by_step": by_step}


def delta_v_distribution(trajectory_path: str) -> dict:
    """|Δv| per 15-fps step over the mean speed (v = the step's centre difference): where a
    path is interpolated between keyframes the velocity is piecewise constant (|Δv| ≈ 0);
    issue 21's measure on clips without truth. Also the share of steps below 1 %."""
    from poses.io import read_trajectory_table

    table = read_trajectory_table(trajectory_path)
    v = np.diff(table["centers"], axis=0)
    speed = np.nanmean(np.linalg.norm(v, axis=1))
    dv = np.linalg.norm(np.diff(v, axis=0), axis=1) / max(speed, 1e-12)
    dv = dv[np.isfinite(dv)]
    if not len(dv):
        return {}
    q = np.quantile(dv, [0.1, 0.25, 0.5, 0.75, 0.9])
    return {"p10": round(float(q[0]), 3), "p25": round(float(q[1]), 3), "median": round(float(q[2]), 3),
            "p75": round(float(q[3]), 3), "p90": round(float(q[4]), 3),
            "share_below_1pct": round(float((dv < 0.01).mean()), 3), "steps": int(len(dv))}


def run_clip(video: Path, truth: dict | None, preset: str, threads: int) -> list[dict]:
    from sim.video import accuracy_against

    with tempfile.TemporaryDirectory() as tmp:
        config = RunConfig(workdir=tmp, sources=[str(video)], workers=1,
                           # min_registered 0: a partial model is still measured
                           # (its registered count is reported beside its ATE)
                           stages={"sfm": {"preset": preset, "threads": threads, "min_registered": 0.0}})
        pipe = Pipeline(default_stages(), config)
        pipe.run(until="caption-filter", progress=False, log=lambda *a: None)
        cpu0, wall0 = cpu_seconds(), time.perf_counter()
        pipe.run(until="sfm", progress=False, log=lambda *a: None)
        cpu, wall = cpu_seconds() - cpu0, time.perf_counter() - wall0
        entries = []
        for row in pipe.current_view("sfm").to_pylist():
            timings = json.loads(row["timings"] or "{}")
            entry = {"clip": f"{video.stem}:{row['start_s']:.1f}-{row['end_s']:.1f}", "preset": preset,
                     "status": row["status"], "reason": row["reason"], "rung": row["sfm_rung"],
                     "cpu_s": round(cpu, 1), "wall_s": round(wall, 1),
                     "decode_cpu_s": timings.get("decode_cpu_s"), "rung_cpu_s": timings.get("rung_cpu_s"),
                     "attempts": json.loads(row["rung_attempts"] or "[]")}
            if row["trajectory_path"]:  # ok, or dropped as suspect (still measured)
                entry.update(frames=row["frames"], reconstructed=row["reconstructed"], registered=row["registered"],
                             registered_fraction=row["registered_fraction"], mapper=row["mapper"],
                             mapped=row.get("mapped"), localised=row.get("localised"),
                             interpolated_share=row.get("interpolated_share"),
                             localise_cpu_s=timings.get("localise_cpu_s"),
                             joint_cpu_s=timings.get("joint_cpu_s"),
                             focal_px=round(row["focal_px"], 1), suspect=json.loads(row["suspect_reasons"]),
                             delta_v_over_speed=delta_v_distribution(row["trajectory_path"]))
                if "translation_observable" in row:
                    entry["translation_observable"] = row["translation_observable"]
                if truth:
                    acc = accuracy_against(row["trajectory_path"], truth)
                    entry.update(ate_pct=round(acc["ate_pct"], 4), rot_err_deg=round(acc["rot_err_deg"], 3),
                                 **step_errors(row["trajectory_path"], truth, acc["scale"]),
                                 focal_true_px=round(truth["K"][0][0], 1))
                    if "rotation only" in (row["mapper"] or ""):
                        rotation_only_entry(entry)
            else:
                entry["error"] = f"{row['error_class']}: {row['error_message']}"
            entries.append(entry)
        split_run_cpu(entries, cpu, wall)
        return entries


def rotation_only_entry(entry: dict) -> None:
    """A rotation-only row holds every centre at the origin: its ATE and step lengths and
    directions are not measurements, so they are not reported (rotations are)."""
    for key in ("ate_pct", "rpe_trans_rel_mean", "rpe_trans_rel_median", "rpe_dir_deg_mean", "rpe_dir_deg_median"):
        entry[key] = None
    for errors in (entry.get("rpe_by_step") or {}).values():
        errors[1:] = [None, None]


def split_run_cpu(entries: list[dict], cpu: float, wall: float) -> None:
    """One run can make several clips (shot-split cuts a shot): each row gets the run's
    CPU-s in proportion to what its own item measured (decode + every rung's COLMAP child);
    ``run_cpu_s`` keeps the run's total."""
    own = [(e.get("decode_cpu_s") or 0) + sum((e.get("rung_cpu_s") or {}).values()) for e in entries]
    for entry, part in zip(entries, own):
        share = part / sum(own) if sum(own) > 0 else 1 / len(entries)
        entry.update(run_cpu_s=round(cpu, 1), cpu_s=round(cpu * share, 1), wall_s=round(wall * share, 1))


def sound(entry: dict) -> bool:
    """Reconstructed and not suspect (what the ladder counts as success)."""
    return entry["status"] == "ok"


def decode_costs(video: Path, seconds: float = 5.0) -> dict:
    """CPU-s to bring a clip's 15-fps frames to 360p: old path against new."""
    import cv2

    from poses.video import frame_to_array, iter_frames_at

    cv2.setNumThreads(1)
    ticks = np.arange(0.0, seconds, 1 / 15)

    def old():
        for _, _, frame, _ in iter_frames_at(video, ticks, hold_last=False):
            image = frame.to_ndarray(format="bgr24")
            cv2.resize(image, (round(image.shape[1] * 360 / image.shape[0]), 360), interpolation=cv2.INTER_AREA)

    def new():
        for _, _, frame, _ in iter_frames_at(video, ticks, hold_last=False, skip_unneeded=True):
            frame_to_array(frame, 360)

    def decode_only():
        for _ in iter_frames_at(video, ticks, hold_last=False):
            pass

    out = {}
    for name, fn in (("old", old), ("new", new), ("decode_only", decode_only)):
        runs = []
        for _ in range(3):
            c0 = time.process_time()
            fn()
            runs.append(time.process_time() - c0)
        out[f"{name}_cpu_s"] = round(min(runs), 3)
    out["saving"] = round(1 - out["new_cpu_s"] / out["old_cpu_s"], 3)
    return out


def upscaled_real_clip(cache: Path) -> Path:
    """The real clip scaled to 1920x1080 (H.264 with B-frames, as real 1080p footage has)."""
    import av
    from fractions import Fraction

    out = cache / "shaky_hills-1080p.mp4"
    if out.exists():
        return out
    cache.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp.mp4")
    with av.open(str(REAL_CLIP)) as src, av.open(str(tmp), "w") as dst:
        stream = dst.add_stream("libx264", rate=Fraction(30000, 1001))
        stream.width, stream.height, stream.pix_fmt = 1920, 1080, "yuv420p"
        stream.options = {"crf": "20", "preset": "veryfast"}
        for i, frame in enumerate(src.decode(video=0)):
            big = av.VideoFrame.from_ndarray(frame.to_ndarray(width=1920, height=1080, format="rgb24"), format="rgb24")
            big.pts = i
            for packet in stream.encode(big):
                dst.mux(packet)
        for packet in stream.encode():
            dst.mux(packet)
    tmp.replace(out)
    return out


def summarise(rows: list[dict]) -> dict:
    """Per preset: clips reconstructed and not suspect, CPU-s; per ladder rung: clips tried
    and reconstructed, CPU-s when tried; whether the ladder covers fast ∪ paper."""
    presets = list(dict.fromkeys(r["preset"] for r in rows))
    # one shot can become several clips (shot-split): a clip is kind + time range
    name = lambda r: f"{r['kind']}@{r['clip'].rsplit(':', 1)[-1]}"  # noqa: E731
    by = {(name(r), r["preset"]): r for r in rows}
    clips = list(dict.fromkeys(name(r) for r in rows))
    out = {"sound_per_preset": {p: sorted(name(r) for r in rows if r["preset"] == p and sound(r)) for p in presets},
           "cpu_s_per_preset": {p: round(sum(r["cpu_s"] for r in rows if r["preset"] == p), 1) for p in presets}}
    rungs = {}
    for r in rows:
        for attempt in r["attempts"] if r["preset"] == "ladder" else []:
            stats = rungs.setdefault(attempt["rung"], {"tried": 0, "sound": 0, "clips_sound": [], "cpu_s": []})
            stats["tried"] += 1
            stats["cpu_s"].append((r.get("rung_cpu_s") or {}).get(attempt["rung"]))
            if attempt["outcome"] == "ok":
                stats["sound"] += 1
                stats["clips_sound"].append(name(r))
    out["ladder_rungs"] = rungs
    if {"fast", "paper", "ladder"} <= set(presets):
        compared = [c for c in clips if all((c, p) in by for p in ("fast", "paper", "ladder"))]
        union = {c for c in compared if sound(by[(c, "fast")]) or sound(by[(c, "paper")])}
        out["ladder_covers_union_of_fast_and_paper"] = {
            "clips": compared, "union": sorted(union),
            "ladder": sorted(c for c in compared if sound(by[(c, "ladder")])),
            "covered": all(sound(by[(c, "ladder")]) for c in union)}
        cpu_paper = sum(by[(c, "paper")]["cpu_s"] for c in compared)
        out["cpu_ratio_paper_over"] = {p: round(cpu_paper / max(sum(by[(c, p)]["cpu_s"] for c in compared), 1e-9), 2)
                                       for p in ("fast", "ladder")}
    out["per_kind"] = per_kind(rows)
    out["targets_1080p"] = targets_1080p(out["per_kind"])
    out["targets_rpe"] = targets_rpe(out["per_kind"])
    return out


def per_kind(rows: list[dict]) -> dict:
    """Per stress kind and preset: whole-item CPU-s (decode and every rung included; summed
    when shot-split made several clips of one kind) and the worst clip's ATE; per kind,
    paper's CPU-s over fast's and over the ladder's."""
    out = {}
    for kind in dict.fromkeys(r["kind"] for r in rows):
        presets = {}
        for preset in dict.fromkeys(r["preset"] for r in rows if r["kind"] == kind):
            mine = [r for r in rows if r["kind"] == kind and r["preset"] == preset]
            ates = [r.get("ate_pct") for r in mine]
            presets[preset] = {
                "clips": len(mine), "status": [r["status"] for r in mine], "rung": [r["rung"] for r in mine],
                "cpu_s": round(sum(r["cpu_s"] for r in mine), 1),
                # a clip with no model has no ATE: the kind then has none either
                "ate_pct": None if None in ates else max(ates),
                # per 15-fps step (worst clip of the kind), and how much of it was interpolated
                **{k: _worst([r.get(k) for r in mine]) for k in RPE_KEYS},
                "interpolated_share": _worst([r.get("interpolated_share") for r in mine]),
                # false: some clip's translation was not observable, so its step lengths and
                # directions are not measurements (a pan's, a rotation-only hover's)
                "translation_observable": all(r.get("translation_observable") is not False for r in mine),
                "localise_cpu_s": round(sum(r.get("localise_cpu_s") or 0 for r in mine), 2),
                "joint_cpu_s": round(sum(r.get("joint_cpu_s") or 0 for r in mine), 2)}
        entry = {"presets": presets}
        same = same_steps_as_paper([r for r in rows if r["kind"] == kind])
        if same:
            entry["same_steps_as_paper"] = same
        if "paper" in presets:
            entry["cpu_ratio_paper_over"] = {
                p: round(presets["paper"]["cpu_s"] / max(presets[p]["cpu_s"], 1e-9), 2)
                for p in ("fast", "ladder") if p in presets}
        out[kind] = entry
    return out


RPE_KEYS = ("rot_err_deg_per_step", "rpe_trans_rel_median", "rpe_dir_deg_median")
RPE_STATS = {"rot_err_deg_per_step": (0, np.mean), "rpe_trans_rel_median": (1, np.median),
             "rpe_dir_deg_median": (2, np.median)}
"""Each RPE key: its column in ``rpe_by_step`` and the statistic over the steps."""


def same_steps_as_paper(rows: list[dict]) -> dict:
    """The ladder's and paper's RPE over the steps both measured (``rpe_by_step``), per key:
    a preset that leaves frames out (paper registered 43 of the 60 frames of the 4-s pan)
    is otherwise compared over fewer, other steps. Worst clip of the kind for each, as the
    all-steps numbers are (so with several clips the two worst may be different clips;
    ``steps`` is the fewest over the clips); only clips both rows recorded per step count,
    and {} when none did (runs before the record existed). A step counts where both of its
    frames have a pose, measured or interpolated (``step_errors``; the stress clips have
    0 % interpolated)."""
    by = {(r["clip"], r["preset"]): r.get("rpe_by_step") for r in rows}
    clips = [c for c in dict.fromkeys(r["clip"] for r in rows) if by.get((c, "ladder")) and by.get((c, "paper"))]
    if not clips:
        return {}
    out = {}
    for key, (column, stat) in RPE_STATS.items():
        values = {"ladder": [], "paper": []}
        steps = []
        for clip in clips:
            ladder, paper = by[(clip, "ladder")], by[(clip, "paper")]
            both = [k for k in ladder if k in paper and ladder[k][column] is not None and paper[k][column] is not None]
            steps.append(len(both))
            for name, table in (("ladder", ladder), ("paper", paper)):
                values[name].append(round(float(stat([table[k][column] for k in both])), 4) if both else None)
        out[key] = {"ladder": _worst(values["ladder"]), "paper": _worst(values["paper"]), "steps": min(steps)}
    return out
TARGET_RPE_RATIO = 1.25       # issue 21: the default's per-step errors within 1.25x of paper's ...
RPE_NOISE_FLOOR = {"rot_err_deg_per_step": 0.05, "rpe_trans_rel_median": 0.05, "rpe_dir_deg_median": 3.0}
"""... unless both are below these (a ratio of two tiny errors compares noise)."""
TARGET_INTERPOLATED_SHARE = 0.05  # ... with at most 5 % of the frames interpolated


def _worst(values):
    """The largest value, None if any clip has none (no model, no truth)."""
    return None if not values or None in values else max(values)


def targets_rpe(kinds: dict) -> dict:
    """Issue 21's targets per kind for the ladder (the default): each per-step error within
    ``TARGET_RPE_RATIO`` of paper's (or under the noise floor), interpolated share at most
    ``TARGET_INTERPOLATED_SHARE``. Compared over the steps both measured where the rows
    record them (``same_steps_as_paper``), else over each row's own."""
    out = {}
    for kind, entry in kinds.items():
        presets = entry["presets"]
        if "ladder" not in presets:
            continue
        mine, paper = presets["ladder"], presets.get("paper")
        result = {"interpolated_share": mine["interpolated_share"],
                  "interpolated_ok": (mine["interpolated_share"] is not None
                                      and mine["interpolated_share"] <= TARGET_INTERPOLATED_SHARE)}
        same = entry.get("same_steps_as_paper", {})
        if paper is not None:
            for key in RPE_KEYS:
                a, b = mine.get(key), paper.get(key)
                if a is None or b is None:
                    result[key] = None
                    continue
                result[key] = {"ladder": a, "paper": b, "ratio": round(a / max(b, 1e-9), 2)}
                if same.get(key) and same[key]["ladder"] is not None and same[key]["paper"] is not None:
                    # judged on the steps both measured; the all-steps numbers stay beside them
                    result[key] = {"all_steps": result[key], "steps": same[key]["steps"],
                                   "ladder": same[key]["ladder"], "paper": same[key]["paper"],
                                   "ratio": round(same[key]["ladder"] / max(same[key]["paper"], 1e-9), 2)}
                    a, b = same[key]["ladder"], same[key]["paper"]
                if (key != "rot_err_deg_per_step" and not mine.get("translation_observable", True)
                        and not paper.get("translation_observable", True)):
                    result[key]["ok"] = None  # not judged: neither row measured a translation
                    result[key]["why"] = "translation unobservable"
                    continue
                result[key]["ok"] = bool(a <= max(TARGET_RPE_RATIO * b, RPE_NOISE_FLOOR[key]))
        out[kind] = result
    return out


FORWARD_KINDS = ("forward5", "forward10", "forward20")
TARGET_CPU_RATIO = 10.0   # issue 12: whole-item CPU at least 10x below paper's at 1080p ...
TARGET_ATE_RATIO = 1.5    # ... with ATE at most 1.5x paper's on the forward flights
ATE_NOISE_FLOOR_PCT = 0.2  # below this share of the path, an ATE ratio compares noise


def targets_1080p(kinds: dict) -> dict:
    """Issue 12's target per forward-flight kind, for fast and for the ladder against paper:
    CPU ratio >= 10 and ATE <= 1.5x paper's. When paper's ATE is under the noise floor the
    ratio is not judged; the ATE must then itself be under the floor (said in ``ate_note``)."""
    out = {}
    for kind in FORWARD_KINDS:
        presets = kinds.get(kind, {}).get("presets", {})
        if "paper" not in presets:
            continue
        paper = presets["paper"]
        for name in ("fast", "ladder"):
            if name not in presets:
                continue
            mine = presets[name]
            cpu_ratio = kinds[kind]["cpu_ratio_paper_over"][name]
            result = {"cpu_s_paper": paper["cpu_s"], f"cpu_s_{name}": mine["cpu_s"], "cpu_ratio": cpu_ratio,
                      "cpu_ok": cpu_ratio >= TARGET_CPU_RATIO,
                      "ate_pct_paper": paper["ate_pct"], f"ate_pct_{name}": mine["ate_pct"],
                      "status_paper": paper["status"], f"status_{name}": mine["status"]}
            sound_here = all(s == "ok" for s in mine["status"])
            if mine["ate_pct"] is None or paper["ate_pct"] is None:
                result.update(ate_ratio=None, ate_ok=None, ate_note="no ATE (a clip has no model)")
            else:
                result["ate_ratio"] = round(mine["ate_pct"] / max(paper["ate_pct"], 1e-9), 2)
                if paper["ate_pct"] < ATE_NOISE_FLOOR_PCT:
                    result["ate_ok"] = mine["ate_pct"] <= max(TARGET_ATE_RATIO * paper["ate_pct"], ATE_NOISE_FLOOR_PCT)
                    result["ate_note"] = (f"paper's ATE {paper['ate_pct']} % is under the {ATE_NOISE_FLOOR_PCT} % "
                                          f"noise floor: judged as ATE <= {ATE_NOISE_FLOOR_PCT} %, not the ratio")
                else:
                    result["ate_ok"] = result["ate_ratio"] <= TARGET_ATE_RATIO
            if not all(s == "ok" for s in paper["status"]):
                result["paper_note"] = "paper's own result is not sound here"
            result["met"] = bool(result["cpu_ok"] and result["ate_ok"] and sound_here)
            out[f"{kind}:{name}"] = result
    return out


def main() -> int:
    from sim.stress import STRESS_KINDS, render_stress_clip

    parser = argparse.ArgumentParser()
    parser.add_argument("--kinds", default="pan60,orbit,forward10,hover",
                        help=f"stress clip kinds, comma-separated, 'all' ({', '.join(STRESS_KINDS)}) "
                             "or 'none' (only the real clip)")
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--fps", type=int, default=30)
    parser.add_argument("--size", default="360x640", help="HEIGHTxWIDTH of the rendered clips")
    parser.add_argument("--presets", default="fast,paper,ladder")
    parser.add_argument("--paper-kinds", default=None,
                        help="run paper only on these kinds (comma-separated; default: every clip)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--no-real", action="store_true", help="leave out the shipped real clip")
    parser.add_argument("--decode", action="store_true", help="also measure the 1080p decode path")
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "sfm.json"))
    parser.add_argument("--summarise", metavar="JSON", help="recompute the summary of an earlier run's file")
    parser.add_argument("--merge-into", metavar="JSON",
                        help="put this run's rows into an earlier run's file (replacing rows of the same "
                             "kind and preset) and summarise that file again")
    args = parser.parse_args()
    if args.summarise:
        path = Path(args.summarise)
        earlier = json.loads(path.read_text())
        earlier.update(summarise(earlier["rows"]))
        path.write_text(json.dumps(earlier, indent=1))
        print(json.dumps({k: v for k, v in earlier.items() if k != "rows"}, indent=1))
        return 0
    height, width = (int(v) for v in args.size.split("x"))
    kinds = (list(STRESS_KINDS) if args.kinds == "all" else [] if args.kinds == "none"
             else args.kinds.split(","))
    cache = ROOT / "bench" / "cache" / "sfm-stress"
    run_started = time.perf_counter()

    clips = []
    for kind in kinds:
        started = time.perf_counter()
        clip = render_stress_clip(kind, cache, seconds=args.seconds, fps=args.fps, size=(height, width))
        print(f"clip {clip.video.name} ready in {time.perf_counter() - started:.0f} s", flush=True)
        clips.append((kind, clip.video, clip.truth()))
    if not args.no_real and REAL_CLIP.exists():
        clips.append(("real:shaky_hover", REAL_CLIP, None))

    presets = args.presets.split(",")
    paper_kinds = set(args.paper_kinds.split(",")) if args.paper_kinds else None
    rows = []
    for kind, video, truth in clips:
        for preset in presets:
            if preset == "paper" and paper_kinds is not None and kind not in paper_kinds:
                continue
            for entry in run_clip(video, truth, preset, args.threads):
                entry["kind"] = kind
                rows.append(entry)
                print(json.dumps({k: entry.get(k) for k in (
                    "kind", "preset", "status", "rung", "registered_fraction", "interpolated_share", "ate_pct",
                    "rot_err_deg_per_step", "rpe_trans_rel_median", "rpe_dir_deg_median", "translation_observable",
                    "cpu_s", "localise_cpu_s", "joint_cpu_s")}), flush=True)

    summary = {"size": args.size, "seconds": args.seconds, "fps": args.fps, "threads": args.threads,
               "command": [Path(sys.executable).name, *sys.argv],
               # which SfM code the numbers are of (stages/sfm.py changes often)
               "stages_sfm_sha256": hashlib.sha256((ROOT / "stages" / "sfm.py").read_bytes()).hexdigest(),
               "wall_s": round(time.perf_counter() - run_started, 1),
               "kinds": [k for k, _, _ in clips], "rows": rows, **summarise(rows)}
    if args.decode:
        video = upscaled_real_clip(ROOT / "bench" / "cache")
        summary["decode_1080p_to_360p_5s"] = decode_costs(video)
        print("decode", summary["decode_1080p_to_360p_5s"], flush=True)
    if args.merge_into:
        earlier = json.loads(Path(args.merge_into).read_text())
        replaced = {(r["kind"], r["preset"]) for r in rows}
        merged = [r for r in earlier["rows"] if (r["kind"], r["preset"]) not in replaced] + rows
        summary = {**earlier, "rows": merged, **summarise(merged),
                   "merged": earlier.get("merged", []) + [{"kinds": sorted({k for k, _ in replaced}),
                                                           "presets": presets, "argv": sys.argv[1:],
                                                           "stages_sfm_sha256": summary["stages_sfm_sha256"]}]}
        args.out = args.merge_into
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(summary, indent=1))
    for key in ("sound_per_preset", "cpu_s_per_preset", "ladder_rungs",
                "ladder_covers_union_of_fast_and_paper", "cpu_ratio_paper_over", "per_kind", "targets_1080p",
                "targets_rpe"):
        print(key, json.dumps(summary.get(key)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
