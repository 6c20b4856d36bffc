"""Runner overhead: per-item cost of the runner itself, and a no-op resume over a
100,000-item manifest (target: under 2 s). Writes bench/results/runner_overhead.json.

The stage is ``pipeline.testing.EchoSource``, which does no work, so every second measured
is the runner's: keying, manifest reads, Parquet parts, status rows. Reference in the
same run: a bare loop that builds the same rows without the runner.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pipeline.config import RunConfig  # noqa: E402
from pipeline.runner import Pipeline  # noqa: E402
from pipeline.worker import Task, run_item  # noqa: E402
from pipeline.testing import EchoSource  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--items", type=int, default=100_000)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "runner_overhead.json"))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        sources = [f"item-{i}" for i in range(args.items)]
        config = RunConfig(workdir=tmp, sources=sources, workers=1, part_items=10_000)
        pipe = Pipeline([EchoSource()], config)

        stage, params = EchoSource(), EchoSource.Params()
        started = time.perf_counter()
        for i, source in enumerate(sources[:20_000]):
            run_item(Task(stage, params, f"k{i}", {"source": source, "row_id": str(i)}, tmp))
        bare_per_item = (time.perf_counter() - started) / 20_000

        started = time.perf_counter()
        pipe.run(progress=False, log=lambda *a: None)
        first = time.perf_counter() - started

        timings = []
        for _ in range(3):
            started = time.perf_counter()
            [summary] = Pipeline([EchoSource()], config).run(progress=False, log=lambda *a: None)
            timings.append(time.perf_counter() - started)
            assert summary.ran == 0 and summary.cached == args.items
    result = {
        "items": args.items,
        "first_run_s": round(first, 3),
        "runner_per_item_us": round(first / args.items * 1e6, 1),
        "reference_bare_run_item_per_item_us": round(bare_per_item * 1e6, 1),
        "overhead_ratio_vs_bare": round(first / args.items / bare_per_item, 2),
        "noop_resume_s": round(min(timings), 3),
        "noop_resume_all_s": [round(t, 3) for t in timings],
        "noop_resume_target_s": 2.0,
        "noop_resume_meets_target": min(timings) < 2.0,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))
    print(f"no-op resume of {args.items} items: {result['noop_resume_s']} s (target < 2 s); "
          f"runner per item {result['runner_per_item_us']} us = {result['overhead_ratio_vs_bare']}x "
          f"the bare item call measured in this run")
    return 0


if __name__ == "__main__":
    sys.exit(main())
