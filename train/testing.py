"""A tiny final manifest for tests and benchmarks, built without the pipeline.

It goes through ``dataset.export.export_dataset`` from a fake normalize view (the
way ``tests/test_export.py`` does), so the files are exactly what training reads from a
real run: ``trajectories.parquet``, ``frames/*.parquet``, ``images/``, ``stats.json``.
Paths are smooth synthetic flights (forward motion, slow yaw and climb); images are
random textures tinted per trajectory, with a horizontal ramp so that a flip changes
them.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dataset.export import export_dataset, image_info
from dataset.images import store_jpeg
from dataset.sample import frame_table
from dataset.schema import MOTIONS_PER_IMAGE
from poses.path import integrate

FPS = 15
PER_IMAGE = MOTIONS_PER_IMAGE
WIDTH, HEIGHT = 294, 168
JPEG_QUALITY = 90


def synthetic_path(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions, quats (relative to frame 0) and (n, 6) local motions (last row NaN)."""
    t = np.arange(n - 1) / FPS
    yaw = rng.uniform(-0.03, 0.03) + rng.uniform(0, 0.02) * np.sin(rng.uniform(0.3, 1.0) * t)
    pitch = rng.uniform(-0.005, 0.005) * np.ones_like(t)
    v = np.c_[rng.uniform(-0.2, 0.2) * np.ones_like(t), rng.uniform(-0.1, 0.1) * np.cos(t),
              rng.uniform(0.7, 1.3) * np.ones_like(t)]
    w = np.c_[pitch, yaw, rng.uniform(-0.004, 0.004) * np.sin(2 * t)]
    positions, quats = integrate(np.zeros(3), np.array([1.0, 0, 0, 0]), v, w)
    motion = np.full((n, 6), np.nan)
    motion[:-1] = np.c_[v, w]
    return positions, quats, motion


def texture(rng: np.random.Generator, tint: np.ndarray) -> np.ndarray:
    """A random texture, tinted per trajectory (a scene's look), with a left-to-right ramp."""
    import cv2

    base = rng.integers(0, 256, (HEIGHT // 6, WIDTH // 6, 3), dtype=np.uint8)
    image = cv2.resize(base, (WIDTH, HEIGHT), interpolation=cv2.INTER_LINEAR).astype(np.float32)
    ramp = np.linspace(0, 60, WIDTH, dtype=np.float32)[None, :, None]
    image = np.clip(image * 0.4 + tint * 0.6 + ramp, 0, 255).astype(np.uint8)
    return image[:, :, ::-1]  # RGB (drawn as BGR: the bytes stored are those of earlier fixtures)


def make_tiny_manifest(workdir: Path, videos: int = 3, per_video: int = 2,
                       frames: tuple[int, ...] = (150, 97, 60, 150, 120, 33), seed: int = 0,
                       motions_per_image: int = PER_IMAGE) -> Path:
    """Build ``workdir/dataset`` with ``videos × per_video`` trajectories; the k-th
    trajectory has ``frames[k % len(frames)]`` 15-fps frames, an image every
    ``motions_per_image`` of them. Returns the dataset path."""
    workdir = Path(workdir)
    rng = np.random.default_rng(seed)
    media = workdir / "media"
    rows = []
    for k in range(videos * per_video):
        video, clip = f"video{k // per_video}", k % per_video
        n = frames[k % len(frames)]
        positions, quats, motion = synthetic_path(n, rng)
        folder = media / "normalize" / f"item{k}"
        folder.mkdir(parents=True, exist_ok=True)
        image_frames = np.arange(0, n, motions_per_image)
        tint = rng.uniform(0, 200, 3).astype(np.float32)
        stored = {int(i): store_jpeg(texture(rng, tint), media, JPEG_QUALITY) for i in image_frames}
        trajectory_id = f"traj{k:03d}"
        frames_table = frame_table(trajectory_id, positions, quats, motion[:-1, :3], motion[:-1, 3:],
                                   clip * 10 + np.arange(n) / FPS, motions_per_image, stored)
        pq.write_table(frames_table, folder / "frames.parquet")
        (folder / "normalized.tum").write_text("# t x y z qx qy qz qw\n")
        rows.append({"status": "ok", "item_key": f"{seed:032d}{k:032d}", "data_version": f"v{seed}-{k}",
                     "trajectory_id": trajectory_id, "video_id": video, "clip_id": f"{video}/{clip}",
                     "start_time_s": clip * 10.0, "frames_path": str(folder / "frames.parquet"),
                     "normalized_tum_path": str(folder / "normalized.tum"),
                     "num_images": len(image_frames), "num_frames": n, "trajectory_duration_s": n / FPS,
                     "fpv": [True, None, False][k % 3], "max_speed_ratio": 1.5, "ukf_score": 0.05,
                     "scale": 1.0, "width": WIDTH, "height": HEIGHT})
    return export_dataset(pa.Table.from_pylist(rows), workdir, log=lambda *a: None,
                          images=image_info(motions_per_image, (HEIGHT, WIDTH), JPEG_QUALITY))


def one_thread():
    """For a module-scoped autouse fixture: torch on one thread while the module runs. On
    a shared 2-core machine, two OpenMP threads that spin for a busy core make the tiny
    models of the tests 10–50× slower."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def ddp_worker(rank: int, world: int, port: int, dataset: str, out: str, overrides: list, result: str) -> None:
    """One process of a CPU DDP run (``torch.multiprocessing.spawn`` target, gloo, the
    environment ``torchrun`` would set). Rank 0 writes the per-step losses to ``result``."""
    import json
    import os

    import torch
    import torch.distributed as dist

    from train.trainer import Trainer, load_config

    torch.set_num_threads(1)
    os.environ.update({"MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "RANK": str(rank),
                       "LOCAL_RANK": str(rank), "WORLD_SIZE": str(world)})
    trainer = Trainer(dataset, out, load_config(None, overrides), log=lambda *a: None)
    trainer.run()
    if rank == 0:
        Path(result).write_text(json.dumps({"history": trainer.history, "world": trainer.world}))
    dist.destroy_process_group()
