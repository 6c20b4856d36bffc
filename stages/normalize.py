"""normalize: an accepted path → the training sample (SPEC §1 conventions).

Per trajectory (the segment ukf-score wrote: the longest gap-free run on an exact 15-fps
grid, which ukf-threshold kept):

- poses relative to the first frame (``t' = R0ᵀ (C − C0)``, ``q' = q0⁻¹ ⊗ q``), scaled
  so the mean camera speed is 1 unit per 15-fps frame (``scale`` in the row);
- motions ``(v, ω)`` at 15 fps in the local frame of the current pose, one per frame
  (the last frame has none);
- image frames at 3 fps (every 5th frame: 5 motions per image), decoded from the clip,
  resized to ``image_width × image_height`` and stored once per content hash under
  ``media/images/ab/<sha256>.jpg``.

Per-frame rows go to ``frames.parquet`` in the item's key folder (+ a TUM file of the
normalised path). After the stage runs, ``finalize`` exports the dataset (see
``dataset.export``): the final manifest that training reads. The sample and its frame
table are ``dataset.sample``'s, the image store ``dataset.images``'s: one definition for
every writer of a final manifest.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa

from dataset.export import export_dataset, image_info
from dataset.images import fit, store_jpeg
from dataset.sample import frame_table, normalized_path
from manifests.hashing import sha256_file
from pipeline.config import bounded
from pipeline.stage import Context, Result, Stage, fail, ok
from poses import FPS
from poses.io import read_path_table, write_tum
from poses.video import CorruptVideo, frames_at
from quality.observability import MEASURES as OBSERVABILITY_MEASURES


@dataclass
class NormalizeParams:
    image_fps: int = bounded(3, ge=1, le=FPS)
    """Image frames per second; must divide 15 (15 / image_fps motions per image)."""
    image_width: int = bounded(294, ge=8)
    """Stored image width in pixels (the authors' release: 168 × 294)."""
    image_height: int = bounded(168, ge=8)
    """Stored image height in pixels."""
    jpeg_quality: int = bounded(95, ge=1, le=100)
    """JPEG quality of the stored images."""


FPV_WORD = re.compile(r"\bfpv\b", re.IGNORECASE)


def fpv_flag(title: str | None) -> bool | None:
    """True when the title says FPV; None (unknown) otherwise — a title that does not say
    FPV is no evidence that the footage is not."""
    return True if title and FPV_WORD.search(title) else None


class Normalize(Stage):
    name = "normalize"
    upstream = "ukf-threshold"
    code_version = "4"
    Params = NormalizeParams
    libraries = ("opencv-python-headless", "av")
    carry = ("video_id", "clip_id", "width", "height", "preset", "sfm_rung", "registered_fraction",
             "interpolated_share",  # sfm: share of the clip's 15-fps poses interpolated, not measured
             "reproj_error", "focal_px", "scale", "max_speed_ratio", "ukf_score",
             # ukf-threshold's verdict (false: positions unreliable, rotations kept) and the numbers behind it
             "translation_observable", *OBSERVABILITY_MEASURES)
    columns = {
        "trajectory_id": pa.string(), "num_frames": pa.int32(), "num_images": pa.int32(),
        "trajectory_duration_s": pa.float64(), "start_time_s": pa.float64(), "fpv": pa.bool_(),
        "frames_path": pa.string(), "frames_sha256": pa.string(), "normalized_tum_path": pa.string(),
    }
    unversioned = frozenset({"frames_path", "normalized_tum_path"})

    def process(self, row: dict, params: NormalizeParams, ctx: Context) -> Result:
        if FPS % params.image_fps:
            return fail("ValueError", f"image_fps must divide {FPS}, got {params.image_fps}")
        per_image = FPS // params.image_fps
        try:
            video_times, centers, quats, interpolated = read_path_table(row["segment_path"])
        except (OSError, KeyError) as exc:
            return fail(type(exc).__name__, f"{row['clip_id']}: cannot read {row['segment_path']}: {exc}")
        positions, rel_q, v, w = normalized_path(centers, quats, row["scale"])
        n = len(video_times)
        image_frames = list(range(0, n, per_image))
        try:
            images = frames_at(row["video_path"], [float(video_times[i]) for i in image_frames])
        except CorruptVideo as exc:
            return fail("CorruptVideo", f"{row['clip_id']}: {exc}")
        size = (params.image_height, params.image_width)  # decoded frames are BGR
        stored = {i: store_jpeg(fit(img[:, :, ::-1], size), ctx.workdir / "media", params.jpeg_quality)
                  for i, img in zip(image_frames, images)}
        trajectory_id = ctx.item_key[:32]
        frames = frame_table(trajectory_id, positions, rel_q, v, w, video_times, per_image, stored, interpolated)
        staging, out_dir = ctx.staging_dir(), ctx.output_dir
        import pyarrow.parquet as pq
        pq.write_table(frames, staging / "frames.parquet")
        write_tum(staging / "normalized.tum", frames["t"].to_numpy(), positions, rel_q,
                  "normalised: first frame at the origin, mean speed 1/frame")
        return ok([{"trajectory_id": trajectory_id, "num_frames": n,
                    "num_images": len(image_frames), "trajectory_duration_s": n / FPS,
                    "start_time_s": float(video_times[0]), "fpv": fpv_flag(row.get("title")),
                    "frames_path": str(out_dir / "frames.parquet"),
                    "frames_sha256": sha256_file(staging / "frames.parquet"),
                    "normalized_tum_path": str(out_dir / "normalized.tum")}])

    def finalize(self, view: pa.Table, params: NormalizeParams, workdir: Path, log=print) -> None:
        export_dataset(view, workdir, log=log, images=image_info(
            FPS // params.image_fps, (params.image_height, params.image_width), params.jpeg_quality))
