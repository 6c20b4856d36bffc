"""UKF filter throughput: ten-second trajectories per second per core (target ≥ 50, i.e.
250k reconstructions in under 1.5 CPU-hours). Writes bench/results/ukf.json.

Inputs: every 10-s window (150 frames at 15 fps) of the real EuRoC and UZH-FPV paths in
../shared/data/trajectories, each through ``evaluate_path`` exactly as the stage runs it
(rules, UKF forward pass, RTS smoother, score). Reference in the same run: the same
filter through filterpy's own per-sigma-point loop (``engine="filterpy"``) on a subset.
CPU time of this one process (``time.process_time``), so one core.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
# one BLAS thread: per-core numbers
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

from sim.corrupt import real_windows  # noqa: E402
from quality.rules import ScoreParams, evaluate_path  # noqa: E402


def throughput(windows, engine: str, repeat: int = 1) -> tuple[float, list[float]]:
    params = ScoreParams(engine=engine)
    evaluate_path(windows[0][1], windows[0][2], params)  # warm caches and imports
    scores = []
    started = time.process_time()
    for _ in range(repeat):
        scores = [evaluate_path(c, q, params)["score"] for _, c, q in windows]
    return repeat * len(windows) / (time.process_time() - started), scores


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", default=str(ROOT.parent / "shared" / "data" / "trajectories"))
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--reference-windows", type=int, default=6)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "ukf.json"))
    args = parser.parse_args()
    windows = real_windows(args.data)
    fast, fast_scores = throughput(windows, "fast", args.repeat)
    subset = windows[:args.reference_windows]
    reference, ref_scores = throughput(subset, "filterpy")
    agree = max(abs(a - b) for a, b in zip(fast_scores[:len(subset)], ref_scores) if a is not None)
    result = {"windows": len(windows), "frames_per_window": len(windows[0][1]),
              "fast_trajectories_per_s_per_core": round(fast, 2),
              "filterpy_loop_trajectories_per_s_per_core": round(reference, 2),
              "ratio_fast_over_filterpy_loop": round(fast / reference, 2),
              "max_score_difference": agree, "target_per_s_per_core": 50,
              "cpu_hours_for_250k": round(250_000 / fast / 3600, 3)}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))
    print(f"ukf: {fast:.1f} trajectories/s/core (target 50), {fast / reference:.1f}× filterpy's "
          f"per-point loop ({reference:.2f}/s), scores agree to {agree:.1e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
