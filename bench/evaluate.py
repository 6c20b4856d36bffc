"""Closed-loop evaluation cost of the learned policies: one episode at a time against
batched episodes (sim/vector.py), quiet and beside a busy neighbour process. Writes
bench/results/evaluate.json and prints the ratios against today's code path, measured in
the same run.

- ``loop``: real episodes (procedural scenes, Embree RGB + depth, swept-sphere collision,
  the backbones on every image, the decoder) for DVGFormer and RT-1 at the committed CPU
  run's size (docs/training-run/train.toml) and at the paper's (384-d, 12 layers, 6
  heads), random weights (the cost does not depend on them), the CPU run's tiny
  backbones in the loop. Modes: ``today`` (``run_episode`` one at a time, torch's default
  threads: the code path before issue 20), ``single`` (one at a time on one thread: the
  thread budget's ``policy_threads``), ``batch8`` / ``batch32`` (``run_episodes``, one
  thread), and for the paper-size DVGFormer on the quiet machine ``batch8_2t`` (batched on
  torch's default threads: the evidence for one thread). Rates: episodes (and 3-fps decisions) per CPU-second of
  this process (every thread's CPU counts; the neighbour's does not) and per wall-second.
- ``path_10s``: the paper-size DVGFormer decoding a whole 10-s path (30 frames, 150
  motions), features given: the KV cache against re-computation (per-call costs at 1, 10,
  20, 30 frames, interpolated over the 150 calls, as bench/inference.py estimates it), at
  batch 1 on one thread (and on torch's default threads, quiet).
- ``backbones``: DINOv2-S/14 with registers + Depth-Anything-V2-Small (the real
  architectures, random weights) per image at batch 1 and 8: what the paper-size model
  pays on top of the loop's tiny backbones (``paper_backbones``: the loop's paper-size
  DVGFormer rates with that cost added, composed from the two measurements).

Busy neighbour: a second Python process spinning on the other core for the whole
condition (this machine has 2). Short episodes and few of them keep it to minutes on a
quiet 2-core machine (2-s episodes; 1 on today's path, the slowest, 2 one at a time, 8
and 32 batched); on a shared one under a load of 10+ it takes 20–30 min, so the result
file is written after every section and ``--update`` re-measures some models into it.

    .venv/bin/python bench/evaluate.py [--seconds 2] [--models dvgformer-paper,rt1-paper] [--update]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

TORCH_DEFAULT_THREADS = torch.get_num_threads()  # before anything sets it: today's path ran on this

from pipeline.threads import policy_threads, set_threads, thread_budget  # noqa: E402
from sim.env import DroneEnv, EnvConfig, StartConfig, load_world  # noqa: E402
from sim.evaluate import run_episode  # noqa: E402
from sim.scenes import SceneConfig, scene_ids  # noqa: E402
from sim.starts import episode_start  # noqa: E402
from sim.vector import EnvBatch, run_episodes  # noqa: E402
from train.baseline import RT1Baseline, RT1Config  # noqa: E402
from train.data import Normalizer  # noqa: E402
from train.features import FeatureExtractor  # noqa: E402
from train.infer import LearnedPolicy, generate  # noqa: E402
from train.model import PREFIX, DVGFormer, DVGFormerConfig, parameter_count  # noqa: E402

PAPER_SIZE = {"hidden_size": 384, "n_layer": 12, "n_head": 6}
NORM = Normalizer([0.0, 0.0, 1.0, 0.0, 0.0, 0.0], [0.05] * 6)
"""Forward at the mean speed with a little of the model's output: mostly free flights."""


def cpu_size(kind: str) -> dict:
    """The committed CPU run's model size (docs/training-run/train.toml)."""
    table = tomllib.loads((ROOT / "docs" / "training-run" / "train.toml").read_text())[kind]
    return {k: table[k] for k in ("hidden_size", "n_layer", "n_head")}


def build_model(kind: str, size: dict, dino_dim: int):
    torch.manual_seed(0)
    if kind == "rt1":
        return RT1Baseline(RT1Config(**size, dino_dim=dino_dim, dropout=0.0)).eval()
    return DVGFormer(DVGFormerConfig(**size, dino_dim=dino_dim, dropout=0.0)).eval()


class Neighbour:
    """A busy process on another core while the block runs (``with Neighbour(True):``)."""

    def __init__(self, busy: bool):
        self.busy, self.process = busy, None

    def __enter__(self):
        if self.busy:
            from pipeline.worker import die_with_parent

            # dies with this process, even when it is killed before __exit__
            self.process = subprocess.Popen([sys.executable, "-c", "while True: pass"], preexec_fn=die_with_parent)
            time.sleep(0.5)
        return self

    def __exit__(self, *exc):
        if self.process is not None:
            self.process.kill()
            self.process.wait()


def timed(fn):
    """(result, wall s, CPU s of this process) of ``fn()``."""
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def prepare_episodes(n: int, seconds: float):
    """``n`` starts on two small evaluation scenes (built before any timing), the env config."""
    scene = SceneConfig(size_m=200.0, cell_m=3.0)
    config = EnvConfig(seconds=seconds, resolution="168x294", scene=scene, start=StartConfig(clear_ahead_m=10.0))
    out = []
    per_scene = (n + 1) // 2
    for sid in scene_ids("eval", 2, ("forest", "plain")):
        world = load_world(sid, scene, config.shading, config.radius_m)
        for k in range(per_scene):
            w, pose, _ = episode_start(world, sid, k, False, "training", config.start)
            out.append({"scene": w, "start": k, "pose": pose})
    return config, out[:n]


def loop_rates(policy_of, config, episodes, mode: str) -> dict:
    """Fly ``episodes`` in ``mode``; rates per CPU-second and per wall-second."""
    policy = policy_of()
    threads = TORCH_DEFAULT_THREADS if mode in ("today", "batch8_2t") else policy_threads(thread_budget(1))
    set_threads(threads)
    if mode in ("today", "single"):
        def fly():
            return [run_episode(DroneEnv(config), policy, o["scene"], o["start"], pose=o["pose"]) for o in episodes]
    else:
        def fly():
            return run_episodes(EnvBatch(config, len(episodes)), policy, episodes)
    records, wall, cpu = timed(fly)
    frames = int(sum(-(-r["steps"] // 5) for r in records))  # 3-fps decisions: one per 5 steps begun
    return {"episodes": len(records), "frames": frames, "threads": threads, "wall_s": round(wall, 3),
            "cpu_s": round(cpu, 3), "episodes_per_cpu_s": round(len(records) / cpu, 4),
            "episodes_per_wall_s": round(len(records) / wall, 4), "frames_per_cpu_s": round(frames / cpu, 3),
            "collided": int(sum(r["collided"] for r in records))}


def path_10s(busy: bool) -> dict:
    """The paper-size DVGFormer's 10-s path, features given: cached vs re-computed, batch 1,
    on one thread (and, quiet, on torch's default threads)."""
    model = build_model("dvgformer", PAPER_SIZE, 384)
    c = model.config
    g = torch.Generator().manual_seed(0)
    out = {}
    with Neighbour(busy), torch.inference_mode():
        for threads in sorted({1, TORCH_DEFAULT_THREADS}) if not busy else [1]:
            set_threads(threads)
            dino, depth = torch.randn(30, 1, 45, 384, generator=g), torch.rand(30, 1, 5, 9, generator=g) + 0.1
            noise = torch.randn(1, 384, generator=g)
            generate(model, NORM, lambda t, p, q: (dino[t], depth[t]), 3, noise)  # warm-up
            _, cached, _ = timed(lambda: generate(model, NORM, lambda t, p, q: (dino[t], depth[t]), 30, noise))
            # one call without the cache re-runs everything before it: time it at 1, 10, 20, 30 frames
            tokens = model.frame_tokens(torch.zeros(1, 30, 7), dino[:, 0][None], depth[:, 0][None],
                                        torch.zeros(1, 30, 5, 6)).flatten(1, 2)
            seq = torch.cat([model.prefix_tokens(noise, torch.tensor([2])), tokens], 1)
            at = {f: timed(lambda: model.run(seq[:, :PREFIX + f * c.tokens_per_frame]))[1] for f in (1, 10, 20, 30)}
            per_call = np.interp(np.arange(1, 31), list(at), list(at.values()))
            recompute = float(per_call.sum() * c.motions_per_frame)
            out[f"batch1_threads{threads}"] = {"cached_s": round(cached, 3), "recompute_estimated_s": round(recompute, 2),
                                               "ratio": round(recompute / cached, 1)}
    return out


def backbones() -> dict:
    """CPU-s per image of the real backbone architectures, batch 1 and 8, one thread and two."""
    sys.path.insert(0, str(ROOT / "bench"))
    from inference import full_size_backbones

    extractor = full_size_backbones(False).eval()
    images = np.random.default_rng(0).integers(0, 255, (8, 168, 294, 3), dtype=np.uint8)
    out = {}
    with torch.inference_mode():
        for threads in sorted({1, TORCH_DEFAULT_THREADS}):
            set_threads(threads)
            extractor(images[:1])  # warm-up
            for B in (1, 8):
                _, wall, cpu = timed(lambda: extractor(images[:B]))
                out[f"batch{B}_threads{threads}"] = {"wall_s_per_image": round(wall / B, 4),
                                                     "cpu_s_per_image": round(cpu / B, 4)}
    tiny = FeatureExtractor.tiny(0, 32)
    set_threads(1)
    tiny(images[:1])
    for B in (1, 8):
        _, wall, cpu = timed(lambda: tiny(images[:B]))
        out[f"tiny_batch{B}_threads1"] = {"wall_s_per_image": round(wall / B, 4), "cpu_s_per_image": round(cpu / B, 4)}
    return out


def summarise(result: dict) -> dict:
    """Ratios, the composed paper-backbone rates and the checks against the targets, from
    the raw measurements (``--summarise FILE`` recomputes them for a written result)."""
    result["ratios_vs_today"], result["ratios_vs_single"] = {}, {}
    for name, per in result["loop"].items():
        for condition in ("quiet", "busy_neighbour"):
            if condition not in per:
                continue
            for base, key in (("today", "ratios_vs_today"), ("single", "ratios_vs_single")):
                b = per[condition][base]
                result[key].setdefault(name, {})[condition] = {
                    mode: {"per_cpu_s": round(r["episodes_per_cpu_s"] / b["episodes_per_cpu_s"], 2),
                           "per_wall_s": round(r["episodes_per_wall_s"] / b["episodes_per_wall_s"], 2)}
                    for mode, r in per[condition].items() if mode != base}
    b = result.get("backbones")
    loop = result["loop"].get("dvgformer-paper", {})
    if b and loop:
        tiny = {1: b["tiny_batch1_threads1"]["cpu_s_per_image"], 8: b["tiny_batch8_threads1"]["cpu_s_per_image"]}
        paper = {1: b["batch1_threads1"]["cpu_s_per_image"], 8: b["batch8_threads1"]["cpu_s_per_image"]}
        paper_today = b[f"batch1_threads{result['torch_default_threads']}"]["cpu_s_per_image"]
        composed = {"note": "the loop's dvgformer-paper CPU-s with the tiny backbones' per-image CPU-s replaced by "
                            "the real architectures' (today: batch 1 on torch's default threads; single: batch 1, "
                            "one thread; batch 8 and 32: batch 8's per-image cost, one thread), quiet machine's "
                            "backbone timing"}
        for condition in ("quiet", "busy_neighbour"):
            if condition not in loop:
                continue
            rows = {}
            for mode, per_image in (("today", paper_today - tiny[1]), ("single", paper[1] - tiny[1]),
                                    ("batch8", paper[8] - tiny[8]), ("batch32", paper[8] - tiny[8])):
                r = loop[condition][mode]
                rows[mode] = {"episodes_per_cpu_s": round(r["episodes"] / (r["cpu_s"] + r["frames"] * per_image), 4)}
            for mode in rows:
                rows[mode]["ratio_vs_today"] = round(rows[mode]["episodes_per_cpu_s"] / rows["today"]["episodes_per_cpu_s"], 2)
                rows[mode]["ratio_vs_single"] = round(rows[mode]["episodes_per_cpu_s"] / rows["single"]["episodes_per_cpu_s"], 2)
            composed[condition] = rows
        result["paper_backbones"] = composed
    result["targets"] = {"batched_paper_dvgformer_per_cpu_s_vs_today": 5.0,
                         "cached_10s_path_vs_recompute_busy_neighbour": 10.0}
    best = lambda ratios: {c: max(v[m]["per_cpu_s"] for m in ("batch8", "batch32")) for c, v in ratios.items()}
    result["checks"] = {
        "batched_paper_dvgformer_per_cpu_s_vs_today": best(result["ratios_vs_today"].get("dvgformer-paper", {})),
        "batched_paper_dvgformer_per_cpu_s_vs_single": best(result["ratios_vs_single"].get("dvgformer-paper", {})),
        "cached_10s_path_vs_recompute_busy_neighbour": result.get("path_10s", {}).get("busy_neighbour", {})
        .get("batch1_threads1", {}).get("ratio")}
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="episode length (default 2 s: 6 frames)")
    parser.add_argument("--today", type=int, default=1, help="episodes on today's path (default 1: the slowest)")
    parser.add_argument("--single", type=int, default=2, help="episodes one at a time on one thread (default 2)")
    parser.add_argument("--update", action="store_true", help="keep what --out holds besides what this run measures")
    parser.add_argument("--models", default="dvgformer-paper,rt1-paper,dvgformer-cpu,rt1-cpu")
    parser.add_argument("--skip-backbones", action="store_true", help="no paper-size backbone timing")
    parser.add_argument("--skip-path", action="store_true", help="no 10-s path timing")
    parser.add_argument("--summarise", metavar="FILE", help="recompute the ratios and checks of a written result")
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "evaluate.json"))
    args = parser.parse_args()
    if args.summarise:
        result = summarise(json.loads(Path(args.summarise).read_text()))
        Path(args.summarise).write_text(json.dumps(result, indent=1))
        print(json.dumps({k: result[k] for k in ("checks", "targets", "ratios_vs_today", "ratios_vs_single")}, indent=1))
        return 0
    started = time.perf_counter()
    config, episodes = prepare_episodes(32, args.seconds)
    extractor = FeatureExtractor.tiny(0, 32)
    out = Path(args.out)
    result = json.loads(out.read_text()) if args.update and out.is_file() else {"loop": {}}
    result.update({"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
                   "torch_default_threads": TORCH_DEFAULT_THREADS, "thread_budget": thread_budget(1),
                   "episode": {"seconds": args.seconds, "resolution": config.resolution, "scene_size_m": 200.0,
                               "today": args.today, "single": args.single, "batch8": 8, "batch32": len(episodes),
                               "backbones_in_loop": "tiny (the CPU run's: docs/training-run/train.toml)"}})
    result.setdefault("load_average", {})

    def save(section: str) -> None:  # after every section: a long run killed half-way keeps what it measured
        result["load_average"][section] = [round(x, 2) for x in os.getloadavg()]
        summarise(result)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=1))

    if not args.skip_path:
        result["path_10s"] = {c: path_10s(c == "busy_neighbour") for c in ("quiet", "busy_neighbour")}
        print("10-s path:", json.dumps(result["path_10s"]), flush=True)
        save("path_10s")
    if not args.skip_backbones:
        result["backbones"] = backbones()
        print("backbones:", json.dumps(result["backbones"]), flush=True)
        save("backbones")
    modes = {"today": episodes[:args.today], "single": episodes[:args.single], "batch8": episodes[:8],
             "batch32": episodes}
    for name in args.models.split(","):
        kind, size_name = name.split("-")
        size = cpu_size(kind) if size_name == "cpu" else PAPER_SIZE
        model = build_model(kind, size, extractor.dino_dim)
        policy_of = lambda: LearnedPolicy(model, NORM, extractor, seed=0)
        run_episodes(EnvBatch(config, 2), policy_of(), episodes[:2])  # warm-up (lazy initialisation)
        per = result["loop"][name] = {"parameters": parameter_count(model), **size}
        for condition in ("quiet", "busy_neighbour"):
            with Neighbour(condition == "busy_neighbour"):
                extra = name == "dvgformer-paper" and condition == "quiet"
                todo = {**modes, **({"batch8_2t": episodes[:8]} if extra else {})}
                per[condition] = {mode: loop_rates(policy_of, config, eps, mode) for mode, eps in todo.items()}
            print(f"{name} {condition}: " + ", ".join(
                f"{mode} {r['episodes_per_cpu_s']:.3f} ep/CPU-s ({r['episodes_per_wall_s']:.3f}/wall-s)"
                for mode, r in per[condition].items()), flush=True)
            save(f"{name} {condition}")
    result["bench_wall_s"] = round(time.perf_counter() - started, 1)
    save("end")
    print(json.dumps({k: result[k] for k in ("checks", "targets", "ratios_vs_today", "ratios_vs_single")}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
