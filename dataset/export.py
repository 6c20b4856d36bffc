"""The final manifest: the dataset export that training and evaluation read.

``WORKDIR/dataset/`` (README "Final manifest" documents every column)::

    trajectories.parquet        one row per trajectory
    frames/part-00000.parquet   one row per 15-fps frame (poses, motions, image refs)
    images/ab/<sha256>.jpg      3-fps image frames, content-addressed (hard links)
    tum/<trajectory_id>.txt     normalised paths as TUM text (evo reads them)
    stats.json                  counts, hours, motion mean/std, speed distribution
    items.json                  the normalize item keys and row versions it was built from
    VERSION                     hash of items.json

Both Parquet layouts load with ``datasets.load_dataset("parquet", data_files=...)``.
The export is rebuilt from exactly the current rows whenever they change. ``dataset`` is
a symlink to ``.datasets/<VERSION>/``: a new export is built beside the old one and the
link is swapped by one rename, so at every instant ``dataset`` is the old export or the
new one, whole (a kill anywhere leaves one of them).
"""
from __future__ import annotations

import json
import os
import shutil
import uuid
from pathlib import Path
from typing import Protocol

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from dataset.images import JPEG_QUALITY
from dataset.schema import (DEPTH_COLUMNS, EXPORT_VERSION, IMAGE_SIZE, MOTION_COLUMNS, MOTIONS_PER_IMAGE,
                            TRAJECTORIES_PER_PART, TRAJECTORY_COLUMNS)
from manifests.folders import ForeignFolderError
from manifests.hashing import sha256_json
from manifests.store import atomic_write_bytes


def ok_rows(view: pa.Table) -> pa.Table:
    return view.filter(pc.equal(view["status"], "ok")).sort_by("trajectory_id")


def image_info(motions_per_image: int = MOTIONS_PER_IMAGE, image_size=IMAGE_SIZE, jpeg_quality: int = JPEG_QUALITY) -> dict:
    """What ``stats.json`` records about the images, which the reader checks and a policy's
    observations must match."""
    return {"motions_per_image": int(motions_per_image), "image_size": [int(image_size[0]), int(image_size[1])],
            "jpeg_quality": int(jpeg_quality)}


class DatasetWriter(Protocol):
    """Writes an export's tables and files into a fresh folder; ``export_dataset`` versions,
    describes (``stats.json``) and publishes it. Another format is one class with these
    two members, passed as ``export_dataset(..., writer=...)``."""
    name: str

    def write(self, folder: Path, rows: pa.Table, records: list[dict], media: Path) -> list[pa.Table]:
        """Write the export of ``rows`` (the ok normalize rows; ``records`` the same as
        dicts) into ``folder``; returns the frame tables, for the statistics."""


class ParquetWriter:
    """Today's layout (module doc): Parquet tables, TUM files, hard-linked images."""
    name = "parquet"

    def write(self, folder: Path, rows: pa.Table, records: list[dict], media: Path) -> list[pa.Table]:
        (folder / "frames").mkdir(parents=True)
        (folder / "tum").mkdir()
        frame_tables = []
        for part, start in enumerate(range(0, max(len(records), 1), TRAJECTORIES_PER_PART)):
            tables = [pq.read_table(r["frames_path"]) for r in records[start:start + TRAJECTORIES_PER_PART]]
            if tables:
                table = pa.concat_tables(tables, promote_options="default")
                pq.write_table(table, folder / "frames" / f"part-{part:05d}.parquet")
                frame_tables.append(table)
        for r in records:
            shutil.copyfile(r["normalized_tum_path"], folder / "tum" / f"{r['trajectory_id']}.txt")
        for table in frame_tables:
            stored = [c for c in ("image_path", DEPTH_COLUMNS[1]) if c in table.column_names]
            for rel in set(p for c in stored for p in table[c].to_pylist() if p):
                target = folder / rel
                target.parent.mkdir(parents=True, exist_ok=True)
                try:
                    os.link(media / rel, target)
                except OSError:
                    shutil.copyfile(media / rel, target)
        pq.write_table(rows.select([c for c in TRAJECTORY_COLUMNS if c in rows.column_names]),
                       folder / "trajectories.parquet")
        return frame_tables


def export_dataset(view: pa.Table, workdir: Path, log=print, images: dict | None = None,
                   writer: DatasetWriter | None = None) -> Path:
    """Build ``WORKDIR/dataset`` from the ok rows of the normalize view (if they changed).
    ``images``: ``image_info(...)`` of how the rows' images were made (default: 5 motions
    per image, 168×294, quality 95); ``writer``: the format (default ``ParquetWriter``)."""
    writer = writer or ParquetWriter()
    images = images or image_info()
    rows = ok_rows(view)
    workdir = Path(workdir)
    link, store = workdir / "dataset", workdir / ".datasets"
    items = sorted(zip(rows["item_key"].to_pylist(), rows["data_version"].to_pylist()))
    version = sha256_json({"export": EXPORT_VERSION, "format": writer.name, "images": images, "items": items})[:32]
    if link.is_symlink() and (link / "VERSION").is_file() and (link / "VERSION").read_text().strip() == version:
        return link
    check_export_target(workdir)
    store.mkdir(exist_ok=True)
    for stale in store.glob(".tmp-*"):  # left by an export that was killed
        shutil.rmtree(stale, ignore_errors=True)
    tmp = store / f".tmp-{uuid.uuid4().hex[:8]}"
    records = rows.to_pylist()
    frame_tables = writer.write(tmp, rows, records, workdir / "media")
    stats = {**dataset_statistics(rows, frame_tables), **images}
    atomic_write_bytes(tmp / "stats.json", json.dumps(stats, indent=1).encode())
    atomic_write_bytes(tmp / "items.json", json.dumps({"normalize_items": items}).encode())
    atomic_write_bytes(tmp / "VERSION", (version + "\n").encode())
    publish_export(tmp, workdir, version)
    log(f"dataset: {len(records)} trajectories, {stats['hours']:.3f} h → {link}")
    return link


def check_export_target(workdir: str | Path) -> None:
    """Raise ``ForeignFolderError`` when ``WORKDIR/dataset`` is something no export wrote:
    publishing would have to move it away, and what the pipeline did not create it leaves
    alone. A link (today's exports) or a whole export folder of the days before links is fine."""
    link = Path(workdir) / "dataset"
    if link.is_symlink() or not link.exists():
        return
    if link.is_dir() and (link / "VERSION").is_file() and (link / "trajectories.parquet").is_file():
        return  # an export from before exports were linked: kept as .datasets/legacy-*
    raise ForeignFolderError(f"{link} is not a dataset export (no VERSION and trajectories.parquet in it): it is "
                             f"left alone; move it away or use another --workdir")


def publish_export(tmp: Path, workdir: Path, version: str) -> Path:
    """Rename a finished export folder ``tmp`` (inside ``WORKDIR/.datasets``) to
    ``.datasets/<version>`` and switch the ``WORKDIR/dataset`` link to it by one rename;
    older versions are removed (only what an export made: a folder of the days before
    links is kept as ``.datasets/legacy-*``). Returns the link."""
    link, store = workdir / "dataset", workdir / ".datasets"
    check_export_target(workdir)
    final = store / version
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)
    if link.exists() and not link.is_symlink():  # a folder from before exports were linked
        os.replace(link, store / f"legacy-{uuid.uuid4().hex[:8]}")
    new_link = workdir / f".dataset-link-{uuid.uuid4().hex[:8]}"
    os.symlink(Path(".datasets") / version, new_link)
    os.replace(new_link, link)  # the one step that switches readers to the new export
    for old in store.iterdir():
        if old.name != version and not old.name.startswith("legacy-"):
            shutil.rmtree(old, ignore_errors=True)
    return link


def export_trajectories(workdir: str | Path) -> int:
    """Trajectories in the current ``WORKDIR/dataset`` export (0 when there is none)."""
    table = Path(workdir) / "dataset" / "trajectories.parquet"
    return pq.read_metadata(table).num_rows if table.is_file() else 0


def export_state(workdir: Path) -> str | None:
    """None when ``WORKDIR/dataset`` is a complete export, else what is wrong with it."""
    link = Path(workdir) / "dataset"
    if not link.exists():
        return "no dataset export (WORKDIR/dataset is missing: run normalize again)"
    if not (link / "VERSION").is_file() or not (link / "trajectories.parquet").is_file():
        return f"{link} is incomplete (no VERSION or trajectories.parquet): run normalize again"
    return None


def _quantiles(values) -> dict:
    values = np.asarray([v for v in values if v is not None and np.isfinite(v)], float)
    if not len(values):
        return {}
    qs = np.quantile(values, [0.05, 0.25, 0.5, 0.75, 0.95])
    return {"p5": qs[0], "p25": qs[1], "median": qs[2], "p75": qs[3], "p95": qs[4],
            "max": float(values.max())}


def dataset_statistics(rows: pa.Table, frame_tables: list[pa.Table]) -> dict:
    """Counts, hours, motion normalisation statistics and speed distribution (the motion
    numbers over measured steps only: ``motion_steps``, ``motion_steps_interpolated``)."""
    frames = pa.concat_tables(frame_tables) if frame_tables else None
    stats = {"trajectories": rows.num_rows,
             "videos": len(set(rows["video_id"].to_pylist())) if rows.num_rows else 0,
             "hours": float(sum(rows["trajectory_duration_s"].to_pylist())) / 3600 if rows.num_rows else 0.0,
             "frames": frames.num_rows if frames is not None else 0,
             "images": int(sum(rows["num_images"].to_pylist())) if rows.num_rows else 0,
             "fpv": int(sum(1 for f in rows["fpv"].to_pylist() if f)) if rows.num_rows else 0,
             # kept under unobservable = "mark": positions unreliable, rotations sound
             "translation_unobservable": (int(sum(1 for f in rows["translation_observable"].to_pylist() if f is False))
                                          if "translation_observable" in rows.column_names else 0)}
    if frames is not None and frames.num_rows:
        motion = np.stack([frames[c].to_numpy(zero_copy_only=False).astype(float) for c in MOTION_COLUMNS], 1)
        # a frame's motion is the step to the next frame: measured only if SfM posed both
        # ends (an interpolated step describes the interpolator, not the flight); the last
        # frame of a trajectory has no motion (NaN), so the next row is the step's end
        interpolated = frames["interpolated"].fill_null(False).to_numpy(zero_copy_only=False).astype(bool)
        touches = interpolated | np.r_[interpolated[1:], False]
        has_motion = ~np.isnan(motion).any(1)
        stats["motion_steps"] = int((has_motion & ~touches).sum())
        stats["motion_steps_interpolated"] = int((has_motion & touches).sum())
        motion = motion[has_motion & ~touches]
    if frames is not None and frames.num_rows and len(motion):  # no measured step: none (as the release's)
        stats["motion_columns"] = list(MOTION_COLUMNS)
        stats["motion_mean"] = motion.mean(0).tolist()
        stats["motion_std"] = motion.std(0).tolist()
        stats["speed_per_frame"] = _quantiles(np.linalg.norm(motion[:, :3], axis=1))
        stats["angular_speed_deg_per_frame"] = _quantiles(np.degrees(np.linalg.norm(motion[:, 3:], axis=1)))
    stats["duration_s"] = _quantiles(rows["trajectory_duration_s"].to_pylist()) if rows.num_rows else {}
    stats["max_speed_ratio"] = _quantiles(rows["max_speed_ratio"].to_pylist()) if rows.num_rows else {}
    stats["ukf_score"] = _quantiles(rows["ukf_score"].to_pylist()) if rows.num_rows else {}
    return json.loads(json.dumps(stats, default=float))
