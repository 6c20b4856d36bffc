"""SfM cost and accuracy: the ``paper`` and ``fast`` presets on the same rendered clips.

Each clip is a ~10-second drone shot rendered with ground-truth poses (cached under
bench/cache/). Both presets run through the real sfm stage; CPU-seconds are this
process's plus its children's (the COLMAP child process) as measured by getrusage, so
every thread and every phase counts. Accuracy: ATE of camera centres after Sim(3)
alignment, % of path length, and mean rotation error. Writes bench/results/sfm.json.
Target: fast ≥ 10× fewer CPU-seconds than paper, with ATE ≤ 1.5× paper's.
"""
from __future__ import annotations

import argparse
import json
import resource
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import pyarrow.parquet as pq  # noqa: E402

from pipeline.config import RunConfig  # noqa: E402
from pipeline.runner import Pipeline  # noqa: E402
from sim.paths import Shot  # noqa: E402
from sim.video import DemoVideo, render_video  # noqa: E402
from stages import default_stages  # noqa: E402
from sim.video import accuracy_against  # noqa: E402

CLIPS = [Shot("flyover", 9.9, "meadow", origin=(-150, -100), heading_deg=30),
         Shot("orbit", 9.9, "coast", origin=(-60, 140), heading_deg=90),
         Shot("reveal", 9.9, "alpine", origin=(40, -160), heading_deg=80)]


def cpu_seconds() -> float:
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--clips", type=int, default=2)
    parser.add_argument("--width", type=int, default=960)
    parser.add_argument("--height", type=int, default=540)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--presets", default="paper,fast")
    parser.add_argument("--only", type=int, nargs="*", help="clip indices to run (default: all)")
    args = parser.parse_args()
    cache = ROOT / "bench" / "cache" / f"sfm-{args.width}x{args.height}"
    videos = []
    for i, shot in enumerate(CLIPS[:args.clips]):
        if args.only and i not in args.only:
            continue
        name = f"clip{i}-{shot.kind}"
        if not (cache / f"{name}.mp4").exists():
            started = time.perf_counter()
            render_video(DemoVideo(name, name, [shot], fps=15, width=args.width, height=args.height,
                                   seed=i + 1), cache, cache)
            print(f"rendered {name} in {time.perf_counter() - started:.0f} s")
        videos.append((cache / f"{name}.mp4", json.loads((cache / f"{name}.json").read_text())))

    results = {}
    for preset in args.presets.split(","):
        rows = []
        for video, truth in videos:
            with tempfile.TemporaryDirectory() as tmp:
                config = RunConfig(workdir=tmp, sources=[str(video)], workers=1,
                                   # min_registered 0: a partial model is still measured
                                   # (its registered count is reported beside its ATE)
                                   stages={"sfm": {"preset": preset, "threads": args.threads,
                                                   "min_registered": 0.0}})
                pipe = Pipeline(default_stages(), config)
                pipe.run(until="caption-filter", progress=False, log=lambda *a: None)
                cpu0, wall0 = cpu_seconds(), time.perf_counter()
                pipe.run(until="sfm", progress=False, log=lambda *a: None)
                cpu, wall = cpu_seconds() - cpu0, time.perf_counter() - wall0
                for row in pipe.current_view("sfm").to_pylist():
                    entry = {"clip": f"{video.stem}:{row['start_s']:.1f}-{row['end_s']:.1f}",
                             "status": row["status"], "cpu_s": round(cpu, 1), "wall_s": round(wall, 1)}
                    if row["trajectory_path"]:  # ok, or dropped as suspect (still measured)
                        acc = accuracy_against(row["trajectory_path"], truth)
                        entry.update(reason=row["reason"], registered=row["registered"], reconstructed=row["reconstructed"],
                                     mapper=row["mapper"], ate_pct=round(acc["ate_pct"], 4),
                                     rot_err_deg=round(acc["rot_err_deg"], 3),
                                     suspect=json.loads(row["suspect_reasons"]),
                                     phases=json.loads(row["timings"]))
                    else:
                        entry["error"] = f"{row['error_class']}: {row['error_message']}"
                    rows.append(entry)
                    print(preset, entry)
        results[preset] = rows

    summary = {"resolution": f"{args.width}x{args.height}", "threads": args.threads, "presets": results}
    if {"paper", "fast"} <= set(results):
        def total(p, key):
            return sum(r.get(key, 0) for r in results[p])
        def worst(p):
            return max((r.get("ate_pct", float("inf")) for r in results[p]), default=float("inf"))
        summary["cpu_ratio_paper_over_fast"] = round(total("paper", "cpu_s") / total("fast", "cpu_s"), 2)
        summary["worst_ate_pct"] = {"paper": worst("paper"), "fast": worst("fast")}
        summary["fast_within_1_5x_paper_ate"] = all(
            f.get("ate_pct", float("inf")) <= 1.5 * max(p.get("ate_pct", 0), 0.05)
            for f, p in zip(results["fast"], results["paper"]))
        print(f"CPU-s paper {total('paper', 'cpu_s'):.0f} vs fast {total('fast', 'cpu_s'):.0f}: "
              f"{summary['cpu_ratio_paper_over_fast']}x (target 10x); worst ATE % paper "
              f"{summary['worst_ate_pct']['paper']}, fast {summary['worst_ate_pct']['fast']}")
    out = ROOT / "bench" / "results" / ("sfm.json" if not args.only else f"sfm-only-{'-'.join(map(str, args.only))}.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
