"""The final manifest: the dataset export that training and evaluation read.

``WORKDIR/dataset/`` (README "Final manifest" documents every column)::

    trajectories.parquet        one row per trajectory
    frames/part-00000.parquet   one row per 15-fps frame (poses, motions, image refs)
    images/ab/<sha256>.jpg      3-fps image frames, content-addressed (hard links)
    tum/<trajectory_id>.txt     normalised paths as TUM text (evo reads them)
    stats.json                  counts, hours, motion mean/std, speed distribution
    VERSION                     hash of what it was built from

Both Parquet layouts load with ``datasets.load_dataset("parquet", data_files=...)``.
The export is rebuilt only when its inputs change, into a temporary folder that replaces
the old one by rename: a reader never sees half an export.
"""
from __future__ import annotations

import json
import os
import shutil
import uuid
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from manifests.hashing import sha256_json
from manifests.store import atomic_write_bytes

EXPORT_VERSION = "1"
TRAJECTORIES_PER_PART = 1000
MOTION_COLUMNS = ("vx", "vy", "vz", "wx", "wy", "wz")

TRAJECTORY_COLUMNS = [
    "trajectory_id", "clip_id", "video_id", "start_time_s", "trajectory_duration_s",
    "num_frames", "num_images", "scale", "ukf_score", "max_speed_ratio", "fpv", "preset",
    "registered_fraction", "reproj_error", "focal_px", "width", "height",
]


def ok_rows(view: pa.Table) -> pa.Table:
    return view.filter(pc.equal(view["status"], "ok")).sort_by("trajectory_id")


def export_dataset(view: pa.Table, workdir: Path, log=print) -> Path | None:
    rows = ok_rows(view)
    root = Path(workdir) / "dataset"
    version = sha256_json({"export": EXPORT_VERSION,
                           "rows": sorted(rows["data_version"].to_pylist())})
    if (root / "VERSION").exists() and (root / "VERSION").read_text().strip() == version:
        return root
    for stale in root.parent.glob(".*-dataset-*"):  # left by an export that was killed
        shutil.rmtree(stale, ignore_errors=True)
    tmp = root.with_name(f".tmp-dataset-{uuid.uuid4().hex[:8]}")
    (tmp / "frames").mkdir(parents=True)
    (tmp / "tum").mkdir()
    records = rows.to_pylist()
    frame_tables = []
    for part, start in enumerate(range(0, max(len(records), 1), TRAJECTORIES_PER_PART)):
        tables = [pq.read_table(r["frames_path"]) for r in records[start:start + TRAJECTORIES_PER_PART]]
        if tables:
            table = pa.concat_tables(tables)
            pq.write_table(table, tmp / "frames" / f"part-{part:05d}.parquet")
            frame_tables.append(table)
    for r in records:
        shutil.copyfile(r["normalized_tum_path"], tmp / "tum" / f"{r['trajectory_id']}.txt")
    media = Path(workdir) / "media"
    for table in frame_tables:
        for rel in set(p for p in table["image_path"].to_pylist() if p):
            target = tmp / rel
            target.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.link(media / rel, target)
            except OSError:
                shutil.copyfile(media / rel, target)
    pq.write_table(rows.select([c for c in TRAJECTORY_COLUMNS if c in rows.column_names]),
                   tmp / "trajectories.parquet")
    stats = dataset_statistics(rows, frame_tables)
    atomic_write_bytes(tmp / "stats.json", json.dumps(stats, indent=1).encode())
    atomic_write_bytes(tmp / "VERSION", (version + "\n").encode())
    old = root.with_name(f".old-dataset-{uuid.uuid4().hex[:8]}")
    if root.exists():
        os.replace(root, old)
    os.replace(tmp, root)
    shutil.rmtree(old, ignore_errors=True)
    log(f"dataset: {len(records)} trajectories, {stats['hours']:.3f} h → {root}")
    return root


def _quantiles(values) -> dict:
    values = np.asarray([v for v in values if v is not None and np.isfinite(v)], float)
    if not len(values):
        return {}
    qs = np.quantile(values, [0.05, 0.25, 0.5, 0.75, 0.95])
    return {"p5": qs[0], "p25": qs[1], "median": qs[2], "p75": qs[3], "p95": qs[4],
            "max": float(values.max())}


def dataset_statistics(rows: pa.Table, frame_tables: list[pa.Table]) -> dict:
    """Counts, hours, motion normalisation statistics and speed distribution."""
    frames = pa.concat_tables(frame_tables) if frame_tables else None
    stats = {"trajectories": rows.num_rows,
             "videos": len(set(rows["video_id"].to_pylist())) if rows.num_rows else 0,
             "hours": float(sum(rows["trajectory_duration_s"].to_pylist())) / 3600 if rows.num_rows else 0.0,
             "frames": frames.num_rows if frames is not None else 0,
             "images": int(sum(rows["num_images"].to_pylist())) if rows.num_rows else 0,
             "fpv": int(sum(1 for f in rows["fpv"].to_pylist() if f)) if rows.num_rows else 0}
    if frames is not None and frames.num_rows:
        motion = np.stack([frames[c].to_numpy(zero_copy_only=False).astype(float) for c in MOTION_COLUMNS], 1)
        motion = motion[~np.isnan(motion).any(1)]
        stats["motion_columns"] = list(MOTION_COLUMNS)
        stats["motion_mean"] = motion.mean(0).tolist()
        stats["motion_std"] = motion.std(0).tolist()
        stats["speed_per_frame"] = _quantiles(np.linalg.norm(motion[:, :3], axis=1))
        stats["angular_speed_deg_per_frame"] = _quantiles(np.degrees(np.linalg.norm(motion[:, 3:], axis=1)))
    stats["duration_s"] = _quantiles(rows["trajectory_duration_s"].to_pylist()) if rows.num_rows else {}
    stats["max_speed_ratio"] = _quantiles(rows["max_speed_ratio"].to_pylist()) if rows.num_rows else {}
    stats["ukf_score"] = _quantiles(rows["ukf_score"].to_pylist()) if rows.num_rows else {}
    return json.loads(json.dumps(stats, default=float))


def stage_hours(pipe) -> list[tuple[str, int, float]]:
    """The paper's Table 3 for this workdir: (stage, items, hours) down the pipeline."""
    out = []

    def hours(table, column="duration_s"):
        return float(sum(v for v in table[column].to_pylist() if v)) / 3600

    def status(table, value):
        return table.filter(pc.equal(table["status"], value))

    scrape = pipe.current_view("scrape")
    landscape = status(scrape, "ok")
    portrait = scrape.filter(pc.match_substring(pc.fill_null(scrape["reason"], ""), "portrait"))
    out.append(("raw videos", landscape.num_rows + portrait.num_rows,
                hours(landscape) + hours(portrait)))
    out.append(("w/o portrait", landscape.num_rows, hours(landscape)))
    for name, label, column in (("caption-filter", "clips w/o dialog", "duration_s"),
                                ("sfm", "reconstructed", "duration_s"),
                                ("normalize", "after filtering", "trajectory_duration_s")):
        if name in pipe.by_name:
            ok_ = status(pipe.current_view(name), "ok")
            out.append((label, ok_.num_rows, hours(ok_, column)))
    return out
