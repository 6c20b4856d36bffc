"""``Manifest``: a final manifest read into flat arrays, or a clear refusal.

Everything a reader relies on is checked when it opens the export, and an export it
cannot read is refused with the file and the field: ``stats.json`` (motion statistics,
``motions_per_image``), the columns of both tables, finite poses and motions, the
images the frames name, and the image rows every ``motions_per_image`` frames.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from dataset.images import JPEG_QUALITY
from dataset.schema import DEPTH_COLUMNS, IMAGE_SIZE, MOTION_COLUMNS, MOTIONS_PER_IMAGE, POSE_COLUMNS

FPV_CODES = {False: 0, True: 1, None: 2}
"""Drone-type token: 0 non-FPV, 1 FPV, 2 unknown (the manifest's ``fpv`` is null when the
title does not say FPV)."""

TRAJECTORY_NEEDS = ("trajectory_id", "video_id", "fpv")
FRAME_NEEDS = ("trajectory_id", "frame", *POSE_COLUMNS, *MOTION_COLUMNS, "image_index", "image_sha256", "image_path")


class Manifest:
    """The final manifest's frames and trajectories as flat arrays (one row per frame).

    ``offset[k]`` is the first row of trajectory k; image rows are every
    ``motions_per_image``-th frame (``stats.json``; 5 in exports from before it was
    recorded); ``image_id`` indexes ``image_sha256`` / ``image_path`` (the feature table's
    rows); ``image_size`` (height, width) and ``jpeg_quality`` say how the images were
    stored, which a policy's observations must match (``dataset.images.observation``)."""

    def __init__(self, dataset_dir: str | Path):
        self.dir = Path(dataset_dir)
        if not (self.dir / "trajectories.parquet").is_file():
            raise FileNotFoundError(f"{self.dir} is not a final manifest (no trajectories.parquet): "
                                    "run the pipeline to normalize first (README 'Final manifest')")
        self.stats = self._read_stats()
        version = self.dir / "VERSION"
        self.version = version.read_text().strip() if version.is_file() else None
        trajectories = self._read_table(self.dir / "trajectories.parquet", TRAJECTORY_NEEDS).sort_by("trajectory_id")
        if not trajectories.num_rows:
            raise ValueError(f"{self.dir / 'trajectories.parquet'}: no trajectories (an empty export): nothing to train on")
        frames = self._read_table(self.dir / "frames", FRAME_NEEDS).sort_by([("trajectory_id", "ascending"),
                                                                             ("frame", "ascending")])
        self._check_finite(frames)
        self._check_images(frames)
        self.motions_per_image = self._check_image_rows(frames)
        self.image_size = tuple(self.stats.get("image_size") or IMAGE_SIZE)
        self.jpeg_quality = int(self.stats.get("jpeg_quality") or JPEG_QUALITY)
        ids = frames["trajectory_id"].to_numpy(zero_copy_only=False)
        self.trajectory_id = trajectories["trajectory_id"].to_numpy(zero_copy_only=False)
        self.video_id = trajectories["video_id"].to_numpy(zero_copy_only=False)
        self.fpv = np.array([FPV_CODES[f] for f in trajectories["fpv"].to_pylist()], np.int64)
        self.translation_observable = self._translation_observable(trajectories)
        first = np.searchsorted(ids, self.trajectory_id)
        self.offset = first.astype(np.int64)
        self.n_frames = (np.searchsorted(ids, self.trajectory_id, side="right") - first).astype(np.int64)
        col = lambda c: frames[c].to_numpy(zero_copy_only=False).astype(np.float64)
        self.position = np.stack([col(c) for c in "xyz"], 1)
        self.quat = np.stack([col(c) for c in ("qw", "qx", "qy", "qz")], 1)
        self.motion = np.stack([col(c) for c in MOTION_COLUMNS], 1)  # NaN where null
        # a frame whose pose SfM did not measure (interpolated between measured ones)
        self.interpolated = (frames["interpolated"].fill_null(False).to_numpy(zero_copy_only=False).astype(bool)
                             if "interpolated" in frames.column_names else np.zeros(len(ids), bool))
        sha = frames["image_sha256"]
        has_image = pc.is_valid(sha).to_numpy(zero_copy_only=False)
        self.image_sha256 = sha.filter(has_image).to_numpy(zero_copy_only=False)
        self.image_path = frames["image_path"].filter(has_image).to_numpy(zero_copy_only=False)
        # the renderer's depth beside each image (synthetic sets; None: the export has none)
        self.depth_path = (frames[DEPTH_COLUMNS[1]].filter(has_image).to_pylist()
                           if DEPTH_COLUMNS[1] in frames.column_names else None)
        self.image_id = np.full(len(ids), -1, np.int64)
        self.image_id[has_image] = np.arange(has_image.sum())
        self.n_images = -(-self.n_frames // self.motions_per_image)

    def _read_stats(self) -> dict:
        path = self.dir / "stats.json"
        try:
            stats = json.loads(path.read_text())
        except FileNotFoundError:
            raise ValueError(f"{path}: missing (every export writes it: re-run normalize / synth)") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: not readable JSON ({exc})") from None
        if not isinstance(stats, dict):
            raise ValueError(f"{path}: expected a JSON object, got {type(stats).__name__}")
        for key in ("motion_mean", "motion_std"):
            value = stats.get(key)
            if (not isinstance(value, list) or len(value) != len(MOTION_COLUMNS)
                    or not all(isinstance(v, (int, float)) and np.isfinite(v) for v in value)):
                raise ValueError(f"{path}: {key} must be {len(MOTION_COLUMNS)} finite numbers, got {value!r}")
        return stats

    def _read_table(self, path: Path, needs: tuple[str, ...]) -> pa.Table:
        if not path.exists():
            raise ValueError(f"{path}: missing (the export is incomplete: re-run normalize / synth)")
        try:
            table = pq.read_table(path)
        except (OSError, pa.ArrowException) as exc:
            raise ValueError(f"{path}: not readable Parquet ({exc})") from None
        missing = [c for c in needs if c not in table.column_names]
        if missing:
            raise ValueError(f"{path}: missing columns {missing}")
        return table

    def _check_finite(self, frames: pa.Table) -> None:
        """NaN or inf in a pose (or a non-null motion) would train NaN weights that then
        fly "safely" in the simulator: refused, naming trajectory and frame."""
        for c in POSE_COLUMNS + MOTION_COLUMNS:
            values = frames[c].to_numpy(zero_copy_only=False).astype(np.float64)
            bad = ~np.isfinite(values) if c in POSE_COLUMNS else np.isinf(values)
            if c in POSE_COLUMNS:
                bad |= pc.is_null(frames[c]).to_numpy(zero_copy_only=False)
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise ValueError(f"{self.dir / 'frames'}: column {c} is {values[i]} at trajectory "
                                 f"{frames['trajectory_id'][i].as_py()} frame {frames['frame'][i].as_py()} "
                                 f"({int(bad.sum())} such values): not a usable pose/motion")

    def _check_image_rows(self, frames: pa.Table) -> int:
        """``motions_per_image`` from stats.json, checked against where the images are."""
        k = self.stats.get("motions_per_image", MOTIONS_PER_IMAGE)
        if isinstance(k, bool) or not isinstance(k, int) or k < 1:
            raise ValueError(f"{self.dir / 'stats.json'}: motions_per_image must be a positive integer, got {k!r}")
        shown = pc.is_valid(frames["image_index"]).to_numpy(zero_copy_only=False)
        expected = frames["frame"].to_numpy(zero_copy_only=False) % k == 0
        if (shown != expected).any():
            i = int(np.flatnonzero(shown != expected)[0])
            raise ValueError(f"{self.dir / 'frames'}: trajectory {frames['trajectory_id'][i].as_py()} frame "
                             f"{frames['frame'][i].as_py()} {'has' if shown[i] else 'lacks'} an image, but "
                             f"stats.json says an image every {k} frames (motions_per_image): this export cannot "
                             "be read as it says")
        return k

    def _check_images(self, frames: pa.Table) -> None:
        if self.stats.get("images_missing"):
            return  # an imported release manifest: the trainer says what to do
        paths = [p for p in frames["image_path"].to_pylist() if p]
        missing = [p for p in paths if not (self.dir / p).is_file()]
        if missing:
            raise ValueError(f"{self.dir}: {len(missing)} of {len(paths)} images are missing (e.g. {missing[0]}): "
                             "re-run the export")

    def _translation_observable(self, trajectories: pa.Table) -> np.ndarray:
        """(N,) bool: false only where the manifest says ``translation_observable = false``;
        null, true or no column (synthetic, release, older exports) mean usable."""
        if "translation_observable" not in trajectories.column_names:
            return np.ones(trajectories.num_rows, bool)
        column = trajectories["translation_observable"]
        if not (pa.types.is_boolean(column.type) or pa.types.is_null(column.type)):
            raise ValueError(f"{self.dir / 'trajectories.parquet'}: column translation_observable is "
                             f"{column.type}, expected bool (true, false or null)")
        return pc.fill_null(column.cast(pa.bool_()), True).to_numpy(zero_copy_only=False).astype(bool)

    def __len__(self) -> int:
        return len(self.trajectory_id)


