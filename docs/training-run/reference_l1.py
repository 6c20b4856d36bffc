"""Reference validation L1s for the committed training run (docs/TRAINING-RUN.md): what
predictors that learn nothing score on the same validation windows and motions.

    python docs/training-run/reference_l1.py W/dataset

- ``mean``: always the training mean motion (0 in normalised units) — what a model that
  ignores its inputs converges to under L1 is the median, also printed;
- ``previous``: each motion predicted as the one before it in the same window (the first
  motion of a window has none and is scored as ``median``) — the cheapest use of the
  motion history DVGFormer sees and RT-1 does not.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from train.data import DataConfig, Manifest, Normalizer, WindowDataset  # noqa: E402


def main(dataset: str) -> None:
    manifest = Manifest(dataset)
    config = DataConfig()
    norm = Normalizer.from_stats(manifest.stats, config.position_scale)
    train = WindowDataset(manifest, "train", config, norm)
    val = WindowDataset(manifest, "val", config, norm)
    batch = val.batch(np.arange(len(val)))
    motion = batch["motion"].numpy().reshape(len(val), -1, 6)  # (B, 150, 6) normalised
    mask = batch["motion_mask"].numpy().reshape(len(val), -1)
    tb = train.batch(np.arange(len(train)))
    median = np.median(tb["motion"].numpy().reshape(-1, 6)[tb["motion_mask"].numpy().reshape(-1)], 0)
    l1 = lambda pred: float(np.abs(pred - motion)[mask].mean())  # mean over real motions and the 6 values
    previous = np.concatenate([np.broadcast_to(median, motion[:, :1].shape), motion[:, :-1]], 1)
    prev_ok = np.concatenate([np.zeros_like(mask[:, :1]), mask[:, :-1]], 1)
    previous = np.where(prev_ok[..., None], previous, median)
    out = {"val_windows": len(val), "val_motions": int(mask.sum()), "mean": l1(np.zeros_like(motion)),
           "median": l1(np.broadcast_to(median, motion.shape)), "previous": l1(previous)}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main(sys.argv[1])
