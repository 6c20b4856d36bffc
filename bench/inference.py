"""DVGFormer inference cost on CPU: the KV cache against full re-computation, and the
frozen backbones per image. Writes bench/results/inference.json.

- ``generate_10s_*``: a whole 10-s path (30 frames × 5 transformer calls: one prefill of pose,
  image tokens and ``<BoA>``, then 4 single motion tokens) with the full
  config (12 layers, 384-d; random weights: the cost does not depend on them), features
  given, batch 1 — target: < 2 s of wall with the cache.
- ``step_at_*``: one decoding call (the next motion token) when the context holds
  1, 10, 20 or 30 frames: with the cache it attends over the cached keys; without it the
  whole sequence (up to 2 + 30 × 52 = 1562 tokens) runs again. Target: ≥ 10× at 10 s.
  ``--full-reference`` also times the whole 10-s path without the cache (minutes on 2
  cores); otherwise its total is the sum of the measured per-call costs, interpolated
  over the 150 calls.
- ``backbones_per_image_s``: DINOv2-S/14 with registers and Depth-Anything-V2-Small at
  168×294 (the real architectures; random weights unless ``--pretrained``).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from train.data import Normalizer  # noqa: E402
from train.infer import generate  # noqa: E402
from train.model import PREFIX, DVGFormer, DVGFormerConfig, parameter_count  # noqa: E402


def wall(fn, repeat: int) -> float:
    """Median wall seconds of ``fn()`` over ``repeat`` runs (after one warm-up)."""
    fn()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def full_size_backbones(pretrained: bool):
    from transformers import (AutoModel, AutoModelForDepthEstimation, DepthAnythingConfig,
                              Dinov2WithRegistersConfig)

    from train.features import FeatureExtractor

    if pretrained:
        return FeatureExtractor.pretrained()
    dino = AutoModel.from_config(Dinov2WithRegistersConfig(
        hidden_size=384, num_hidden_layers=12, num_attention_heads=6, intermediate_size=1536,
        num_register_tokens=4, image_size=518, patch_size=14))
    depth = AutoModelForDepthEstimation.from_config(DepthAnythingConfig())  # = Depth-Anything-V2-Small's
    return FeatureExtractor(dino, depth)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--threads", type=int, default=None,
                        help="torch threads (default: the thread budget, pipeline.threads; 0: torch's default)")
    parser.add_argument("--full-reference", action="store_true", help="also time the whole path without the cache")
    parser.add_argument("--pretrained", action="store_true", help="time the real backbone weights (HF cache)")
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "inference.json"))
    args = parser.parse_args()
    if args.threads is None:
        from pipeline.threads import use_thread_budget

        use_thread_budget()
    elif args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    config = DVGFormerConfig(dropout=0.0)
    model = DVGFormer(config).eval()
    norm = Normalizer([0.0] * 6, [1.0] * 6)
    g = torch.Generator().manual_seed(0)
    dino, depth = torch.randn(30, 1, 45, 384, generator=g), torch.rand(30, 1, 5, 9, generator=g) + 0.1
    features = lambda t, p, q: (dino[t], depth[t])
    noise = torch.randn(1, 384, generator=g)
    result = {"machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
              "torch_threads": torch.get_num_threads(), "parameters": parameter_count(model)}

    with torch.no_grad():
        cached = wall(lambda: generate(model, norm, features, 30, noise), args.repeat)
        result["generate_10s_cached_s"] = round(cached, 3)

        # one decoding call at a given context length, with and without the cache
        full_tokens = model.frame_tokens(torch.zeros(1, 30, 7), dino[:, 0][None], depth[:, 0][None],
                                         torch.zeros(1, 30, 5, 6))
        prefix = model.prefix_tokens(noise, torch.tensor([2]))
        seq = torch.cat([prefix, full_tokens.flatten(1, 2)], 1)
        steps = {}
        for frames in (1, 10, 20, 30):
            n = PREFIX + frames * config.tokens_per_frame - 1  # everything before the last motion token
            _, cache = model.run(seq[:, :n], use_cache=True)
            length = cache.get_seq_length()

            def cached_step():
                cache.crop(length - cache.get_seq_length())  # back to n tokens: the same next token each call
                model.run(seq[:, n:n + 1], cache, use_cache=True)

            with_cache = wall(cached_step, args.repeat * 3)
            without = wall(lambda: model.run(seq[:, :n + 1]), args.repeat)
            steps[frames] = (with_cache, without)
            result[f"step_at_{frames}_frames"] = {"tokens": n + 1, "cached_s": round(with_cache, 5),
                                                  "recompute_s": round(without, 4),
                                                  "speedup": round(without / with_cache, 1)}
        # the path without the cache: 5 calls per frame (train.infer.DVGFormerDecoder.step) at growing
        # lengths, interpolated from the samples
        xs = np.array(sorted(steps))
        per_call = np.interp(np.arange(1, 31), xs, [steps[x][1] for x in xs])
        result["generate_10s_recompute_estimated_s"] = round(float(per_call.sum() * config.motions_per_frame), 2)
        if args.full_reference:
            result["generate_10s_recompute_s"] = round(
                wall(lambda: generate(model, norm, features, 30, noise, use_cache=False), 1), 2)
        recompute = result.get("generate_10s_recompute_s", result["generate_10s_recompute_estimated_s"])
        result["ratio_recompute_over_cached_10s_path"] = round(recompute / cached, 1)
        result["ratio_at_10s_step"] = result["step_at_30_frames"]["speedup"]
        result["targets"] = {"cache_speedup_at_10s": 10, "cached_10s_path_s": 2.0}

        extractor = full_size_backbones(args.pretrained).eval()
        images = np.random.default_rng(0).integers(0, 255, (4, 168, 294, 3), dtype=np.uint8)
        x = extractor.preprocess(images)
        dino_s = wall(lambda: extractor.dino(pixel_values=x), max(1, args.repeat // 2)) / len(images)
        depth_s = wall(lambda: extractor.depth(pixel_values=x), max(1, args.repeat // 2)) / len(images)
        result["backbones_per_image_s"] = {"dinov2_s14_registers": round(dino_s, 4),
                                           "depth_anything_v2_small": round(depth_s, 4),
                                           "both": round(dino_s + depth_s, 4),
                                           "weights": "pretrained" if args.pretrained else "random (same architecture)"}
        result["backbones_for_10s_path_s"] = round(30 * (dino_s + depth_s), 2)

    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))
    print(f"10-s path: {cached:.2f} s with the KV cache (target < 2 s), {recompute:.1f} s re-computing "
          f"({result['ratio_recompute_over_cached_10s_path']}×); one step at 10 s: "
          f"{result['ratio_at_10s_step']}× (target ≥ 10×); backbones {dino_s + depth_s:.3f} s/image")
    return 0


if __name__ == "__main__":
    sys.exit(main())
