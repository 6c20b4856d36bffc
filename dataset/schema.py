"""The final manifest's tables: one definition that every writer and reader uses.

``trajectories.parquet`` has one row per trajectory (``TRAJECTORY_COLUMNS``, README "Final
manifest"), ``frames/*.parquet`` one row per 15-fps frame (``FRAME_SCHEMA``). Every
``motions_per_image``-th frame has an image (3 fps by default: 5 motions per image); the
export records it and the image size in ``stats.json`` and the reader checks it.
"""
from __future__ import annotations

import pyarrow as pa

EXPORT_VERSION = "3"  # 3: stats.json records motions_per_image, image_size, jpeg_quality
TRAJECTORIES_PER_PART = 1000
MOTION_COLUMNS = ("vx", "vy", "vz", "wx", "wy", "wz")

FRAME_SCHEMA = pa.schema([
    ("trajectory_id", pa.string()), ("frame", pa.int32()), ("t", pa.float64()),
    ("video_time_s", pa.float64()),
    ("x", pa.float64()), ("y", pa.float64()), ("z", pa.float64()),
    ("qw", pa.float64()), ("qx", pa.float64()), ("qy", pa.float64()), ("qz", pa.float64()),
    *[(c, pa.float64()) for c in MOTION_COLUMNS],
    ("interpolated", pa.bool_()), ("image_index", pa.int32()), ("image_sha256", pa.string()),
    ("image_path", pa.string()),
])
"""One row per 15-fps frame of a trajectory (README "Final manifest")."""

OBSERVABILITY_COLUMNS = (
    "translation_observable", "derotated_parallax_median_deg", "derotated_parallax_p90_deg",
    "parallax_median_deg", "parallax_p90_deg", "parallax_fraction_2deg", "parallax_fraction_5deg",
    "baseline_over_depth", "extent_over_depth", "step_baseline_over_depth")
"""ukf-threshold's verdict on the path's translation and the sfm numbers behind it
(``quality.observability``, which this bottom layer cannot import: kept equal by a test)."""

TRAJECTORY_COLUMNS = [
    "trajectory_id", "clip_id", "video_id", "start_time_s", "trajectory_duration_s",
    "num_frames", "num_images", "scale", "ukf_score", "max_speed_ratio", "fpv", "preset",
    "registered_fraction", "reproj_error", "focal_px", "width", "height",
    "source",  # optional: "synthetic" for `pipeline synth` flights; rows without it still export
    "sfm_rung",  # optional: the ladder rung whose reconstruction this is (preset "ladder")
    "interpolated_share",  # optional: share of the clip's 15-fps poses interpolated, not measured by SfM
    # optional (older rows lack them; null = not measured): can SfM's translation be trusted?
    # (quality.observability; false only under ukf-threshold's unobservable = "mark")
    *OBSERVABILITY_COLUMNS,
]

BASE_TRAJECTORY_SCHEMA = pa.schema([
    ("trajectory_id", pa.string()), ("clip_id", pa.string()), ("video_id", pa.string()),
    ("start_time_s", pa.float64()), ("trajectory_duration_s", pa.float64()),
    ("num_frames", pa.int32()), ("num_images", pa.int32()), ("scale", pa.float64()),
    ("ukf_score", pa.float64()), ("max_speed_ratio", pa.float64()), ("fpv", pa.bool_()),
    ("preset", pa.string()), ("registered_fraction", pa.float64()), ("reproj_error", pa.float64()),
    ("focal_px", pa.float64()), ("width", pa.int64()), ("height", pa.int64()), ("source", pa.string()),
])
"""The types of the ``TRAJECTORY_COLUMNS`` every source can fill (in their order); the
later optional ones (rung, observability) only SfM measures."""

VIEW_SCHEMA = pa.schema([("item_key", pa.string()), ("data_version", pa.string()), ("status", pa.string()),
                         *BASE_TRAJECTORY_SCHEMA,
                         ("frames_path", pa.string()), ("frames_sha256", pa.string()),
                         ("normalized_tum_path", pa.string())])
"""The rows ``dataset.export.export_dataset`` reads (a normalize view; ``pipeline synth``'s
and the test fixtures' rows have this shape)."""

POSE_COLUMNS = ("x", "y", "z", "qw", "qx", "qy", "qz")
"""A frame's pose: position relative to the first frame (normalised units) and the
camera→world rotation relative to it, (w, x, y, z)."""

MOTIONS_PER_IMAGE = 5
"""15-fps motions per image at the default 3 fps (the release's and SPEC's)."""

IMAGE_SIZE = (168, 294)
"""(height, width) of the stored images (the release's)."""

DEPTH_COLUMNS = ("depth_sha256", "depth_path")
"""Optional frame columns of synthetic sets: the renderer's depth of each image frame,
content-addressed like the JPEGs (``dataset.images.store_depth``)."""
