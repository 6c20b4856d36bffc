"""Training throughput: cached frozen features against recomputing the backbones every
step (the release's way), same model, same batches, same run. Writes
bench/results/train_step.json.

Full DVGFormer config (or ``--model rt1``), the real backbone architectures
(DINOv2-S/14 with registers, Depth-Anything-V2-Small; random weights — the cost does not
depend on them), 10-s windows of a synthetic manifest (``train.testing``). One AdamW step
per batch, bf16 autocast on CUDA, fp32 on CPU. "recompute" decodes the window's JPEGs,
flips them as drawn and runs both backbones on them inside the step, as the release does.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from bench.inference import full_size_backbones  # noqa: E402
from train.baseline import RT1Baseline, RT1Config  # noqa: E402
from train.data import DataConfig, Manifest, Normalizer, WindowDataset  # noqa: E402
from train.features import features_for, read_images  # noqa: E402
from train.model import DVGFormer, DVGFormerConfig, parameter_count  # noqa: E402
from train.testing import make_tiny_manifest  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", choices=["dvgformer", "rt1"], default="dvgformer")
    parser.add_argument("--batch", type=int, default=2, help="windows per step")
    parser.add_argument("--steps", type=int, default=2, help="timed steps per mode (after one warm-up)")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "train_step.json"))
    args = parser.parse_args()
    device = torch.device(args.device)
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        dataset = make_tiny_manifest(Path(tmp), videos=1, per_video=args.batch, frames=(150,))
        manifest = Manifest(dataset)
        extractor = full_size_backbones(pretrained=False).to(device).eval()
        t = time.perf_counter()
        table = features_for(manifest, extractor, Path(tmp) / "features", log=lambda *a: None)
        cache_fill_s = time.perf_counter() - t
        config = DataConfig(val_fraction=0.0)
        norm = Normalizer.from_stats(manifest.stats, config.position_scale)
        cached_set = WindowDataset(manifest, "all", config, norm, table)
        raw_set = WindowDataset(manifest, "all", config, norm, None)
        model = (DVGFormer(DVGFormerConfig()) if args.model == "dvgformer" else RT1Baseline(RT1Config())).to(device)
        optimizer = torch.optim.AdamW(model.parameters(), lr=1e-4)
        autocast = lambda: torch.autocast(device.type, dtype=torch.bfloat16, enabled=device.type == "cuda")
        idx = np.arange(args.batch)

        def recompute_features(batch):
            """What the release did inside every step: decode, flip, both backbones."""
            ids, flip = batch["image_id"], batch["flip"]
            valid = ids >= 0
            images = read_images([dataset / manifest.image_path[i] for i in ids[valid].tolist()])
            rows = valid.nonzero()[:, 0]
            images = np.where(flip[rows].numpy()[:, None, None, None], images[:, :, ::-1], images)
            with torch.no_grad(), autocast():
                d, z = extractor(torch.from_numpy(np.ascontiguousarray(images)).to(device))
            dino = torch.zeros(*ids.shape, 45, d.shape[-1], device=device)
            depth = torch.zeros(*ids.shape, 5, 9, device=device)
            dino[valid.to(device)], depth[valid.to(device)] = d.float(), z.float()
            return {**batch, "dino": dino, "depth": depth}

        def step(mode: str, k: int):
            draw = cached_set.draw(np.random.default_rng([0, k]), args.batch)
            if mode == "cached":
                batch = {key: v.to(device) for key, v in cached_set.batch(idx, draw).items()}
            else:
                batch = recompute_features({key: v.to(device) for key, v in raw_set.batch(idx, draw).items()})
            with autocast():
                loss = model(batch)["loss"]
            loss.backward()
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            if device.type == "cuda":
                torch.cuda.synchronize()

        result = {"model": args.model, "parameters": parameter_count(model), "device": str(device),
                  "torch_threads": torch.get_num_threads(), "cpus": os.cpu_count(), "batch_windows": args.batch,
                  "images_per_window": 30, "feature_cache_fill_s": round(cache_fill_s, 2),
                  "feature_cache_images": len(manifest.image_sha256)}
        times = {"cached": [], "recompute": []}
        step("cached", 0)  # warm-up (allocator, kernels)
        step("recompute", 0)
        for k in range(args.steps):  # interleaved, so that drift in a shared machine's load hits both
            for mode in times:
                t = time.perf_counter()
                step(mode, k + 1)
                times[mode].append(time.perf_counter() - t)
        for mode, ts in times.items():
            seconds = float(np.median(ts))
            result[f"{mode}_s_per_step"] = round(seconds, 3)
            result[f"{mode}_samples_per_s"] = round(args.batch / seconds, 3)
        extract = time.perf_counter()
        with torch.no_grad():
            extractor(read_images([dataset / p for p in manifest.image_path[:8]]))
        result["backbones_s_per_image"] = round((time.perf_counter() - extract) / 8, 4)
        result["speedup_cached_over_recompute"] = round(result["recompute_s_per_step"] / result["cached_s_per_step"], 2)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1))
    print(json.dumps(result, indent=1))
    print(f"{args.model} on {device}: {result['cached_samples_per_s']} windows/s with cached features, "
          f"{result['recompute_samples_per_s']} recomputing the backbones "
          f"({result['speedup_cached_over_recompute']}×)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
