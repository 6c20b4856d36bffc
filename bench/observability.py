"""Calibrate ``translation_observable`` on rendered stress clips with ground truth.

Renders (or reuses, under bench/cache/stress/) the stress clips of ``sim.stress`` —
pans at 30/60/120°/s, orbits, hovers, forward flights at 5/10/20 m/s, plus the FPV roll and
the low-texture clips — runs the real sfm stage on each (``fast`` preset unless told
otherwise, ``min_registered`` 0 so a partial model is still measured), and puts the
reconstruction's own parallax and baseline numbers (``quality.observability``) beside
its translation error against the truth (ATE after Sim(3), % of the true path length).

Then, for each candidate number, the threshold that best separates the clips whose
translation is wrong (ATE > 2 % of the path) from the rest: a clip is called observable
when the number is at or above the threshold; the threshold sits at the geometric middle
of the gap between the largest "bad" and the smallest "good" value when the two groups
do not overlap (the gap's ratio is the margin), else where the fewest clips are on the
wrong side. Writes bench/results/observability.json and prints the table.

    .venv/bin/python bench/observability.py                 # the calibration set, once
    .venv/bin/python bench/observability.py --kinds pan60,forward10 --seeds 0
    .venv/bin/python bench/observability.py --focal-check   # + focal-length sensitivity, from the kept models

Models and trajectories are kept under bench/cache/stress/models/ (the numbers can be
recomputed without SfM).
"""
from __future__ import annotations

import argparse
import json
import math
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from manifests.hashing import sha256_file  # noqa: E402
from pipeline.config import RunConfig  # noqa: E402
from pipeline.runner import Pipeline  # noqa: E402
from quality import observability  # noqa: E402
from sim.stress import STRESS_KINDS, render_stress_clip  # noqa: E402
from sim.video import accuracy_against  # noqa: E402
from stages import default_stages  # noqa: E402

CALIBRATION_KINDS = ("pan30", "pan60", "pan120", "orbit", "hover", "forward5", "forward10", "forward20")
"""Motions with well-defined true translation, used to choose the threshold."""
EXTRA_KINDS = ("fpv_roll", "water", "snow")
"""Measured and reported, not used for the threshold (they fail for other reasons)."""
BAD_ATE_PCT = 2.0
"""A translation error above this (% of the true path) is what the verdict must catch."""
CANDIDATES = ("derotated_parallax_median_deg", "derotated_parallax_p90_deg", "parallax_median_deg", "parallax_p90_deg", "parallax_fraction_2deg", "parallax_fraction_5deg",
              "baseline_over_depth", "extent_over_depth", "step_baseline_over_depth")


def cpu_seconds() -> float:
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def measure(clip, preset: str, threads: int) -> list[dict]:
    """The sfm stage on one clip: per sfm row (one, unless shot-split cut the clip), the
    row's observability numbers and its translation error against the truth."""
    with tempfile.TemporaryDirectory() as tmp:
        config = RunConfig(workdir=tmp, sources=[str(clip.video)], workers=1,
                           stages={"sfm": {"preset": preset, "threads": threads, "min_registered": 0.0}})
        pipe = Pipeline(default_stages(), config)
        pipe.run(until="caption-filter", progress=False, log=lambda *a: None)
        cpu0 = cpu_seconds()
        pipe.run(until="sfm", progress=False, log=lambda *a: None)
        cpu = cpu_seconds() - cpu0
        entries = []
        for row in pipe.current_view("sfm").to_pylist():
            entry = {"clip": clip.video.stem, "kind": clip.kind, "seed": clip.seed, "scene": clip.scene,
                     "range_s": [round(row["start_s"], 2), round(row["end_s"], 2)], "sfm_cpu_s": round(cpu, 1),
                     "status": row["status"], "reason": row["reason"]}
            if not row["trajectory_path"]:
                entries.append({**entry, "error": f"{row['error_class']}: {row['error_message']}"})
                continue
            acc = accuracy_against(row["trajectory_path"], clip.truth())
            # keep the model and path beside the clip: the numbers can be recomputed offline
            kept = clip.video.parent / "models" / f"{clip.video.stem}-{preset}-{row['start_s']:.1f}"
            shutil.rmtree(kept, ignore_errors=True)
            shutil.copytree(row["model_dir"], kept / "model")
            shutil.copy(row["trajectory_path"], kept / "trajectory.parquet")
            entries.append({**entry, "registered": row["registered"], "reconstructed": row["reconstructed"],
                            "mapper": row["mapper"], "ate_pct": round(acc["ate_pct"], 4),
                            "rot_err_deg": round(acc["rot_err_deg"], 4), "true_path_m": round(acc["path_length"], 2),
                            **{c: row[c] for c in observability.COLUMNS}})
        return entries


def separate(entries: list[dict], column: str) -> dict:
    """The threshold on one number that best tells bad translations (ATE > BAD_ATE_PCT)
    from good ones, observable ⇔ value ≥ threshold: fewest bad clips called observable
    first (those would reach the final manifest unmarked), then fewest errors in all, then
    the widest gap (threshold at the geometric middle of the gap)."""
    pairs = [(e[column], e["ate_pct"] > BAD_ATE_PCT) for e in entries
             if e.get(column) is not None and e.get("ate_pct") is not None]
    bad = sorted(v for v, is_bad in pairs if is_bad)
    good = sorted(v for v, is_bad in pairs if not is_bad)
    out = {"column": column, "bad_max": bad[-1] if bad else None, "good_min": good[0] if good else None,
           "bad": len(bad), "good": len(good)}
    if not bad or not good:
        return {**out, "separates": None}
    values = sorted(set(v for v, _ in pairs))
    best = None
    for lo, hi in zip(values[:-1], values[1:]):
        cut = math.sqrt(lo * hi) if lo > 0 else hi / 2
        false_observable = sum(v >= cut and is_bad for v, is_bad in pairs)
        false_unobservable = sum(v < cut and not is_bad for v, is_bad in pairs)
        rank = (false_observable, false_observable + false_unobservable, -(hi / lo if lo > 0 else math.inf))
        if best is None or rank < best[0]:
            best = (rank, cut, lo, hi, false_observable, false_unobservable)
    _, cut, lo, hi, false_observable, false_unobservable = best
    return {**out, "separates": false_observable + false_unobservable == 0, "threshold": cut,
            "gap": [lo, hi], "margin": hi / lo if lo > 0 else None,
            "bad_called_observable": false_observable, "good_called_unobservable": false_unobservable}


FOCAL_FACTORS = (0.8, 0.9, 1.1, 1.25)


def focal_sensitivity(model_dir: Path) -> dict:
    """``derotated_parallax_p90_deg`` of a saved model as if its focal length were off by
    each of ``FOCAL_FACTORS`` (the keypoints' bearings recomputed with f × factor)."""
    import numpy as np
    import pycolmap

    arrays = observability.reconstruction_arrays(pycolmap.Reconstruction(str(model_dir)))
    out = {}
    for factor in FOCAL_FACTORS:
        bearings = arrays["bearings"].copy()
        bearings[:, :2] /= factor  # normalised coordinates scale with 1 / f
        bearings /= np.linalg.norm(bearings, axis=1, keepdims=True)
        measured = observability.observability(arrays["centers"], arrays["points"], arrays["track_point"],
                                               arrays["track_camera"], bearings)
        value = measured["derotated_parallax_p90_deg"]
        out[f"{factor:g}"] = round(value, 3) if value == value else None
    return out


def add_focal_sensitivity(path: Path, preset: str) -> None:
    """Recompute the focal sensitivity of every entry of a results file from the models
    kept under bench/cache/stress/models (no SfM run), and write the file back."""
    summary = json.loads(path.read_text())
    models = ROOT / "bench" / "cache" / "stress" / "models"
    for entry in summary["entries"]:
        model = models / f"{entry['clip']}-{preset}-{entry['range_s'][0]:.1f}" / "model"
        if entry.get("ate_pct") is not None and model.is_dir():
            entry["derotated_p90_if_focal_times"] = focal_sensitivity(model)
            print(entry["clip"], entry["range_s"], entry["ate_pct"], entry["derotated_p90_if_focal_times"])
    path.write_text(json.dumps(summary, indent=1))


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--kinds", default=",".join(CALIBRATION_KINDS + EXTRA_KINDS))
    parser.add_argument("--seeds", default="0,1", help="seeds of the calibration kinds (extra kinds: the first)")
    parser.add_argument("--size", default="540x960", help="HxW of the rendered clips")
    parser.add_argument("--fps", type=int, default=30)
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--preset", default="fast")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", help="default: bench/results/observability.json (fast), "
                                      "observability-<preset>.json for another preset")
    parser.add_argument("--focal-check", action="store_true",
                        help="only add the focal-length sensitivity to an existing results file (from the kept models)")
    args = parser.parse_args()
    if args.focal_check:
        add_focal_sensitivity(Path(args.out or ROOT / "bench" / "results" / (
            "observability.json" if args.preset == "fast" else f"observability-{args.preset}.json")), args.preset)
        return 0
    h, w = (int(v) for v in args.size.lower().split("x"))
    seeds = [int(s) for s in args.seeds.split(",")]
    kinds = [k for k in args.kinds.split(",") if k]
    unknown = set(kinds) - set(STRESS_KINDS)
    if unknown:
        parser.error(f"unknown kinds {sorted(unknown)}; known: {', '.join(STRESS_KINDS)}")
    cache = ROOT / "bench" / "cache" / "stress"
    sfm_code = sha256_file(ROOT / "stages" / "sfm.py")
    entries = []
    for kind in kinds:
        for seed in (seeds if kind in CALIBRATION_KINDS else seeds[:1]):
            started = cpu_seconds()
            clip = render_stress_clip(kind, cache, seconds=args.seconds, fps=args.fps, size=(h, w), seed=seed)
            render_s = cpu_seconds() - started
            for entry in measure(clip, args.preset, args.threads):
                entry.update(render_cpu_s=round(render_s, 1), calibration=kind in CALIBRATION_KINDS)
                entries.append(entry)
                print(json.dumps(entry), flush=True)
    calibration = [e for e in entries if e["calibration"] and e.get("ate_pct") is not None]
    candidates = [separate(calibration, c) for c in CANDIDATES]
    summary = {
        "measured": time.strftime("%Y-%m-%d"), "preset": args.preset, "threads": args.threads,
        "clips": {"size": f"{h}x{w}", "fps": args.fps, "seconds": args.seconds, "seeds": seeds},
        "bad_ate_pct": BAD_ATE_PCT,
        "stages_sfm_py_sha256": {"start": sfm_code, "end": sha256_file(ROOT / "stages" / "sfm.py")},
        "current_rule": {"column": "derotated_parallax_p90_deg",
                         "min_derotated_parallax_deg": observability.MIN_DEROTATED_PARALLAX_DEG},
        "entries": entries, "candidates": candidates}
    # how the rule now in quality/observability.py does on these clips
    rule_errors = [e["clip"] for e in calibration
                   if (e["ate_pct"] > BAD_ATE_PCT) == bool(e.get("translation_observable"))]
    summary["current_rule"]["misclassified"] = rule_errors
    missed = [e["clip"] for e in entries if e.get("ate_pct") is not None and e["ate_pct"] > BAD_ATE_PCT
              and e.get("translation_observable") and e.get("status") == "ok"]
    summary["bad_ok_rows_marked_observable"] = missed
    print(f"{'clip':38} {'status':8} {'ATE %':>8} {'rot °':>6} " + " ".join(f"{c[:14]:>14}" for c in CANDIDATES) + " observable")
    for e in entries:
        if e.get("ate_pct") is None:
            print(f"{e['clip']:38} {e.get('status', '-'):8} {e.get('error', '')[:80]}")
            continue
        print(f"{e['clip']:38} {e['status']:8} {e['ate_pct']:8.3f} {e['rot_err_deg']:6.2f} "
              + " ".join(f"{(e[c] if e[c] is not None else float('nan')):14.4f}" for c in CANDIDATES)
              + f" {e['translation_observable']}")
    for c in candidates:
        print(c)
    print("current rule misclassifies:", rule_errors or "none",
          "| ok rows with ATE > 2 % called observable:", missed or "none")
    out = Path(args.out or ROOT / "bench" / "results" /
               ("observability.json" if args.preset == "fast" else f"observability-{args.preset}.json"))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
