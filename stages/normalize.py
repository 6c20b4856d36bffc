"""normalize: an accepted path → the training sample (SPEC §1 conventions).

Per trajectory (the longest gap-free run that ukf-threshold kept):

- poses relative to the first frame (``t' = R0ᵀ (C − C0)``, ``q' = q0⁻¹ ⊗ q``), scaled
  so the mean camera speed is 1 unit per 15-fps frame (``scale`` in the row);
- motions ``(v, ω)`` at 15 fps in the local frame of the current pose, one per frame
  (the last frame has none);
- image frames at 3 fps (every 5th frame: 5 motions per image), decoded from the clip,
  resized to ``image_width × image_height`` and stored once per content hash under
  ``media/images/ab/<sha256>.jpg``.

Per-frame rows go to ``media/normalize/<row_id>/frames.parquet`` (+ a TUM file of the
normalised path). After the stage runs, ``finalize`` exports the dataset (see
``stages.dataset``): the final manifest that training reads.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from manifests.hashing import sha256_bytes
from manifests.store import atomic_write_bytes
from pipeline.stage import Context, Result, Stage, fail, ok
from stages.media import CorruptVideo, frames_at
from stages.motion import motions, relative_to_first
from stages.ukf_threshold import UkfThreshold, load_segment, uniform_path

FPS = 15
MOTION = ("vx", "vy", "vz", "wx", "wy", "wz")

FRAME_SCHEMA = pa.schema([
    ("trajectory_id", pa.string()), ("frame", pa.int32()), ("t", pa.float64()),
    ("video_time_s", pa.float64()),
    ("x", pa.float64()), ("y", pa.float64()), ("z", pa.float64()),
    ("qw", pa.float64()), ("qx", pa.float64()), ("qy", pa.float64()), ("qz", pa.float64()),
    ("vx", pa.float64()), ("vy", pa.float64()), ("vz", pa.float64()),
    ("wx", pa.float64()), ("wy", pa.float64()), ("wz", pa.float64()),
    ("interpolated", pa.bool_()), ("image_index", pa.int32()), ("image_sha256", pa.string()),
    ("image_path", pa.string()),
])


@dataclass
class NormalizeParams:
    image_fps: int = 3
    """Image frames per second (15 / image_fps motions per image)."""
    image_width: int = 294
    """Stored image width in pixels (the authors' release: 168 × 294)."""
    image_height: int = 168
    """Stored image height in pixels."""
    jpeg_quality: int = 95
    """JPEG quality of the stored images."""


FPV_WORD = re.compile(r"\bfpv\b", re.IGNORECASE)


def fpv_flag(title: str | None) -> bool | None:
    """True when the title says FPV; None (unknown) otherwise — a title that does not say
    FPV is no evidence that the footage is not."""
    return True if title and FPV_WORD.search(title) else None


def store_image(image: np.ndarray, media_root: Path, width: int, height: int, quality: int) -> tuple[str, str]:
    import cv2

    resized = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    _, buf = cv2.imencode(".jpg", resized, [cv2.IMWRITE_JPEG_QUALITY, quality])
    data = buf.tobytes()
    digest = sha256_bytes(data)
    rel = Path("images") / digest[:2] / f"{digest}.jpg"
    path = media_root / rel
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, data, durable=False)
    return digest, str(rel)


def normalized_path(centers: np.ndarray, quats: np.ndarray, scale: float):
    """Relative poses (scaled) and local motions of one path."""
    positions, rel_q = relative_to_first(centers, quats)
    positions = positions * scale
    v, w = motions(positions, rel_q)
    return positions, rel_q, v, w


class Normalize(Stage):
    name = "normalize"
    upstream = "ukf-threshold"
    code_version = "2"  # 2: paths resampled to an exact 15-fps grid
    Params = NormalizeParams
    libraries = ("opencv-python-headless", "av")
    columns = {
        **UkfThreshold.columns,
        "trajectory_id": pa.string(), "num_frames": pa.int32(), "num_images": pa.int32(),
        "trajectory_duration_s": pa.float64(), "start_time_s": pa.float64(), "fpv": pa.bool_(),
        "frames_path": pa.string(), "normalized_tum_path": pa.string(),
    }

    def process(self, row: dict, params: NormalizeParams, ctx: Context) -> Result:
        if FPS % params.image_fps:
            return fail("ValueError", f"image_fps must divide {FPS}, got {params.image_fps}")
        per_image = FPS // params.image_fps
        carried = {k: row.get(k) for k in UkfThreshold.columns}
        table, a, b = load_segment(row["trajectory_path"])
        if (a, b) != (row["segment_start"], row["segment_start"] + row["segment_frames"]):
            return fail("StaleTrajectory", f"{row['clip_id']}: {row['trajectory_path']} changed "
                                           f"since ukf-threshold scored it")
        video_times, centers, quats = uniform_path(table, a, b)
        positions, rel_q, v, w = normalized_path(centers, quats, row["scale"])
        source_times = table["t"].to_numpy()[a:b]
        nearest = np.clip(np.searchsorted(source_times, video_times - 1e-9), 0, b - a - 1)
        interpolated = np.asarray(table["interpolated"].to_pylist()[a:b], bool)[nearest]
        n = len(video_times)
        image_frames = list(range(0, n, per_image))
        try:
            images = frames_at(row["video_path"], [float(video_times[i]) for i in image_frames])
        except CorruptVideo as exc:
            return fail("CorruptVideo", f"{row['clip_id']}: {exc}")
        media_root = ctx.workdir / "media"
        stored = {i: store_image(img, media_root, params.image_width, params.image_height,
                                 params.jpeg_quality) for i, img in zip(image_frames, images)}
        trajectory_id = row["row_id"]
        rows = []
        for i in range(n):
            sha, rel = stored.get(i, (None, None))
            # the last frame has no motion to a next one
            motion = dict(zip(MOTION, np.r_[v[i], w[i]].tolist())) if i < n - 1 else dict.fromkeys(MOTION)
            rows.append({
                "trajectory_id": trajectory_id, "frame": i, "t": i / FPS,
                "video_time_s": float(video_times[i]),
                "x": positions[i, 0], "y": positions[i, 1], "z": positions[i, 2],
                "qw": rel_q[i, 0], "qx": rel_q[i, 1], "qy": rel_q[i, 2], "qz": rel_q[i, 3],
                **motion, "interpolated": bool(interpolated[i]),
                "image_index": i // per_image if i in stored else None,
                "image_sha256": sha, "image_path": rel})
        out_dir = ctx.media_dir(self.name) / trajectory_id
        out_dir.mkdir(parents=True, exist_ok=True)
        frames_path = out_dir / "frames.parquet"
        sink = pa.BufferOutputStream()
        import pyarrow.parquet as pq
        pq.write_table(pa.Table.from_pylist(rows, schema=FRAME_SCHEMA), sink)
        atomic_write_bytes(frames_path, sink.getvalue().to_pybytes())
        tum = ["# t x y z qx qy qz qw  (normalised: first frame at the origin, mean speed 1/frame)"]
        tum += [f"{r['t']:.6f} {r['x']:.6f} {r['y']:.6f} {r['z']:.6f} {r['qx']:.8f} {r['qy']:.8f} "
                f"{r['qz']:.8f} {r['qw']:.8f}" for r in rows]
        tum_path = out_dir / "normalized.tum"
        atomic_write_bytes(tum_path, ("\n".join(tum) + "\n").encode())
        return ok([{**carried, "trajectory_id": trajectory_id, "num_frames": n,
                    "num_images": len(image_frames), "trajectory_duration_s": n / FPS,
                    "start_time_s": float(video_times[0]), "fpv": fpv_flag(row.get("title")),
                    "frames_path": str(frames_path), "normalized_tum_path": str(tum_path)}])

    def finalize(self, view: pa.Table, params: NormalizeParams, workdir: Path, log=print) -> None:
        from stages.dataset import export_dataset
        export_dataset(view, workdir, log=log)
