"""``pipeline import-release``: the authors' DroneMotion-99k HDF5 → our final manifest.

    pipeline import-release dataset_full.h5 --workdir W [--limit N] [--poses smoothed|measured]

The release (``hou-yz/dvgformer``) ships its 99,003 filtered trajectories of 13,653
YouTube videos as one HDF5 file, every member a file's bytes stored as a 1-D ``uint8``
dataset (``download_videos.py``: ``hdf[video_id][fname][:]`` written out as a file;
``src/utils/flexible_fs.py``: ``open`` reads ``h5_file[path][:]``)::

    /<YouTube id>/
        data.json                        yt-dlp's info (title, description, resolution, …)
        scenes_updated.csv               scene table: index = scene name ("00001_0"),
                                         columns start, end (timedelta text)
        scene<S>-recons<i>-score<k>[_invalid].csv
                                         one reconstruction, the release's trajectory
        scene<S>-recons<i>-colmap/       cameras.bin, images.bin, points3D.bin
        scene<S>-recons<i>-frames/       3-fps JPEGs: only after the release's own
                                         download_videos.py, which writes into this file

A trajectory CSV (``src/data/drone_path_seq_dataset.py``, ``__getitem__``): line 1
``# <coord_multiplier>``, a header, then one row per 15-fps frame of the scene::

    column 0       frame file name, frameNNNN.jpg: frame N (1-based) of the scene's
                   15-fps extraction from its start (src/preparation/split_scene_frame.py)
    1:4   4:8      tvec, qvec (w, x, y, z)   measured, "all in world coord system":
    8:11  11:14    v, ω                      the camera centre −Rᵀt and Rᵀ of COLMAP's
    14:17 17:21    tvec, qvec                (R, t), i.e. camera→world, COLMAP camera axes
    21:24 24:27    v, ω                      the filter's estimate: what the release trains on

The loader keeps a file only when its score is non-zero and its name lacks ``_invalid``;
so does this import (the others are counted as skipped, not as problems).

Conversion to our conventions (SPEC §1, README "Final manifest"): both are camera→world
with COLMAP's camera axes (x right, y down, z forward) and (w, x, y, z) quaternions, so
the axes stay as they are; the path goes through ``dataset.sample.normalized_path`` —
poses relative to the first frame (``R0ᵀ(C − C0)``, ``q0⁻¹ ⊗ q``), scaled to mean speed
1 per 15-fps frame, local motions ``R_tᵀ(C_{t+1} − C_t)``, ``R_tᵀ log(q_{t+1} ⊗ q_t⁻¹)``
— exactly what our normalize stage writes. The release's own velocity columns are not
used (they are the filter's state; ours are differences of the poses), nor its extra
extrapolated last step. Times: frame N sits at ``scene start + (N − 1)/15`` s.

Images are not in the release (YouTube's terms): every 5th frame keeps its
``image_index`` (the slot), ``image_sha256`` and ``image_path`` are null, ``stats.json``
says ``images_missing``; ``sources.txt`` lists one YouTube URL per video for ``pipeline
run`` (scrape) to download them again, resumably.

Resumable: trajectories are converted in parts of 1000 into
``W/.release-import/<key>/part-NNNNN/`` (each part written to a temporary name and
renamed: whole or absent), so a second run after a kill converts only the missing parts;
the dataset is then assembled in ``W/.datasets/.tmp-*`` and published by one rename of
the ``W/dataset`` symlink, as ``dataset.export.export_dataset`` does. The HDF5 file is
only read.
"""
from __future__ import annotations

import csv
import io
import json
import os
import re
import shutil
import struct
import sys
import uuid
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

# _quantiles: the export's own quantile summary, so the two stats.json agree exactly
from dataset.export import (_quantiles, check_export_target, dataset_statistics, export_trajectories, image_info,
                            publish_export)
from dataset.sample import StaticPath, frame_table, normalized_path, unit_scale
from dataset.schema import BASE_TRAJECTORY_SCHEMA, EXPORT_VERSION, MOTION_COLUMNS, MOTIONS_PER_IMAGE
from manifests.hashing import sha256_json
from manifests.store import atomic_write_bytes
from poses import FPS
from poses.io import write_tum
from poses.path import speeds

IMPORT_VERSION = "1"
TRAJECTORIES_PER_PART = 1000
PER_IMAGE = MOTIONS_PER_IMAGE  # 15-fps frames per 3-fps image, as normalize
MIN_COLUMNS = 27
POSE_COLUMNS = {"smoothed": (14, 17), "measured": (1, 4)}
"""First column of tvec and of qvec in the release CSV for each choice of ``--poses``."""
CSV_NAME = re.compile(r"^scene(?P<scene>[^-]+)-recons(?P<recons>\d+)-score(?P<score>\d+)")
FRAME_NAME = re.compile(r"^frame(\d+)\.jpg$")
FPV_KEYWORDS = ("fpv", "dji avata")  # src/preparation/youtube_download.py, get_video_stat
SOURCE = "release"

class ReleaseError(ValueError):
    """A release trajectory that cannot be imported; the message names the cause."""


@dataclass(frozen=True)
class Entry:
    """One trajectory CSV of the release: ``/<video_id>/<name>``."""
    video_id: str
    name: str

    @property
    def path(self) -> str:
        return f"{self.video_id}/{self.name}"


def youtube_url(video_id: str) -> str:
    return f"https://www.youtube.com/watch?v={video_id}"


def our_video_id(youtube_id: str) -> str:
    """The scrape stage's id for this video (``<extractor key>-<id>``), so trajectories
    imported here and those of a later ``pipeline run`` on the same video share it."""
    from stages.scrape import safe_id  # here, not at the top: `pipeline --help` loads no stage

    return safe_id(f"Youtube-{youtube_id}")


# -- reading the HDF5 ------------------------------------------------------------------------
def file_bytes(node, where: str) -> bytes:
    """A member stored the release's way (a 1-D uint8 dataset holding a file's bytes)."""
    import h5py

    if not isinstance(node, h5py.Dataset):
        raise ReleaseError(f"{where}: a group, not a file")
    data = node[()]
    if isinstance(data, bytes):
        return data
    data = np.asarray(data)
    if data.dtype != np.uint8 or data.ndim != 1:
        raise ReleaseError(f"{where}: expected a file's bytes (1-D uint8), got {data.dtype} {data.shape}")
    return data.tobytes()


def list_entries(h5) -> tuple[list[Entry], Counter]:
    """The trajectory CSVs to import (sorted by video and name) and what was skipped as
    the release's loader skips it."""
    import h5py

    entries, skipped = [], Counter()
    for video_id in sorted(h5.keys()):
        group = h5[video_id]
        if not isinstance(group, h5py.Group):
            skipped["top-level member that is not a video group"] += 1
            continue
        for name in sorted(group.keys()):
            if "-score" not in name or not name.endswith(".csv"):
                continue
            match = CSV_NAME.match(name)
            if match and int(match["score"]) == 0:
                skipped["score 0 (the release's loader skips it)"] += 1
            elif "_invalid" in name:
                skipped["_invalid (the release's loader skips it)"] += 1
            else:  # unrecognised names become problems with their cause, not silence
                entries.append(Entry(video_id, name))
    return entries, skipped


def parse_scenes(data: bytes, where: str) -> dict[str, tuple[float, float]]:
    """scenes_updated.csv → scene name → (start, end) s, as download_videos.py reads it
    (``pd.to_timedelta(...).dt.total_seconds()``); names kept as text."""
    import pandas as pd

    try:
        table = pd.read_csv(io.BytesIO(data), index_col=0, dtype=str)
        start = pd.to_timedelta(table["start"]).dt.total_seconds().to_numpy()
        end = pd.to_timedelta(table["end"]).dt.total_seconds().to_numpy()
    except (KeyError, ValueError, pd.errors.ParserError, UnicodeDecodeError) as exc:
        raise ReleaseError(f"{where}: not a scene table with start and end times ({type(exc).__name__}: {exc})") from None
    return {str(k).strip(): (float(s), float(e)) for k, s, e in zip(table.index, start, end)}


def parse_reconstruction(data: bytes, where: str) -> tuple[list[str], np.ndarray, float | None]:
    """A trajectory CSV → frame file names, the (n, 26) numbers of columns 1–26, and the
    ``# <coord_multiplier>`` header (None when it is not a number)."""
    try:
        lines = data.decode("utf-8").splitlines()
    except UnicodeDecodeError as exc:
        raise ReleaseError(f"{where}: not text ({exc})") from None
    multiplier = None
    if lines and lines[0].startswith("#"):
        try:
            multiplier = float(lines[0].lstrip("#").strip())
        except ValueError:
            pass
    rows = [line for line in lines if line.strip() and not line.lstrip().startswith("#")]
    if len(rows) < 2:
        raise ReleaseError(f"{where}: no pose rows (a header and at least one row expected)")
    fields = []
    for k, row in enumerate(csv.reader(rows[1:])):
        if len(row) < MIN_COLUMNS:
            raise ReleaseError(f"{where}: row {k} has {len(row)} columns; the release's layout has "
                               f"{MIN_COLUMNS} (frame name, measured tvec qvec v ω, estimated tvec qvec v ω)")
        fields.append(row[:MIN_COLUMNS])
    text = np.char.strip(np.array(fields, dtype=str))
    numbers = np.where(text[:, 1:] == "", "nan", text[:, 1:])  # an empty field reads as NaN, as in pandas
    try:
        values = numbers.astype(float)  # one C loop: a Python float() per field costs 5 ms a trajectory
    except ValueError:
        for k, row in enumerate(numbers):  # find the culprit for the message
            for x in row:
                try:
                    float(x)
                except ValueError:
                    raise ReleaseError(f"{where}: row {k} ({text[k, 0]}): not a number: {str(x)!r}") from None
        raise
    return list(text[:, 0]), values, multiplier


def colmap_focal(data: bytes, where: str) -> float:
    """Mean focal length of the first camera of a COLMAP ``cameras.bin``."""
    # model id → number of params; models whose params start fx, fy (the others have one f)
    counts = {0: 3, 1: 4, 2: 4, 3: 5, 4: 8, 5: 8, 6: 12, 7: 5, 8: 4, 9: 5, 10: 12}
    two_focals = {1, 4, 5, 6, 10}
    try:
        (count,) = struct.unpack_from("<Q", data, 0)
        _, model, _, _ = struct.unpack_from("<iiQQ", data, 8)
        params = struct.unpack_from(f"<{counts[model]}d", data, 8 + struct.calcsize("<iiQQ"))
    except (struct.error, KeyError) as exc:
        raise ReleaseError(f"{where}: not a COLMAP cameras.bin ({exc})") from None
    if count < 1:
        raise ReleaseError(f"{where}: no camera")
    return float(np.mean(params[:2]) if model in two_focals else params[0])


@dataclass
class Video:
    """What one video group says about all its trajectories."""
    scenes: dict | None
    scenes_error: str | None
    fpv: bool | None
    width: int | None
    height: int | None


def read_video(h5, video_id: str, problems: list) -> Video:
    group = h5[video_id]
    scenes, scenes_error = None, None
    if "scenes_updated.csv" in group:
        try:
            scenes = parse_scenes(file_bytes(group["scenes_updated.csv"], f"{video_id}/scenes_updated.csv"),
                                  f"{video_id}/scenes_updated.csv")
        except ReleaseError as exc:
            scenes_error = str(exc)
    else:
        scenes_error = (f"{video_id} has no scenes_updated.csv: its trajectories have no time range in the "
                        "video (the release's download_videos.py skips such videos too)")
    fpv = width = height = None
    if "data.json" in group:
        try:
            info = json.loads(file_bytes(group["data.json"], f"{video_id}/data.json"))
            if not isinstance(info, dict):
                raise ValueError(f"a JSON {type(info).__name__}, not yt-dlp's info object")
            text = [str(info.get("title") or "").lower(), str(info.get("description") or "").lower()]
            width, height = info.get("width"), info.get("height")
            if not (width and height) and re.match(r"^\d+x\d+$", str(info.get("resolution", ""))):
                width, height = info["resolution"].split("x")
            width, height = (int(width), int(height)) if width and height else (None, None)
            fpv = any(k in x for k in FPV_KEYWORDS for x in text)  # the release's own is_fpv rule
        except (ReleaseError, ValueError, TypeError) as exc:
            fpv = width = height = None
            problems.append({"trajectory": f"{video_id}/data.json", "severity": "warning",
                             "error": f"unreadable ({exc}): fpv, width and height left null"})
    return Video(scenes, scenes_error, fpv, width, height)


# -- one trajectory ------------------------------------------------------------------------
def trajectory_id_of(video_id: str, scene: str, recons: int) -> str:
    return f"release-{video_id}-scene{scene}-recons{recons}"


def convert_trajectory(h5, entry: Entry, video: Video, poses: str, tum_dir: Path, problems: list):
    """(frames table, trajectories row, provenance) of one release trajectory; raises
    ``ReleaseError`` naming the cause when it cannot be imported."""
    where = entry.path
    match = CSV_NAME.match(entry.name)
    if not match:
        raise ReleaseError(f"{where}: file name is not scene<S>-recons<i>-score<k>.csv")
    scene, recons = match["scene"], int(match["recons"])
    if video.scenes is None:
        raise ReleaseError(video.scenes_error)
    if scene not in video.scenes:
        shown = ", ".join(sorted(video.scenes)[:5])
        raise ReleaseError(f"{where}: scene {scene!r} is not in {entry.video_id}/scenes_updated.csv ({shown}…)")
    scene_start, _ = video.scenes[scene]
    names, values, multiplier = parse_reconstruction(file_bytes(h5[entry.video_id][entry.name], where), where)
    numbers = []
    for k, name in enumerate(names):
        m = FRAME_NAME.match(name)
        if not m:
            raise ReleaseError(f"{where}: row {k}: column 0 is {name!r}, not a frame file name frameNNNN.jpg")
        numbers.append(int(m.group(1)))
    numbers = np.asarray(numbers)
    if len(numbers) < 2:
        raise ReleaseError(f"{where}: {len(numbers)} frame(s); a trajectory needs two to have a motion")
    gaps = np.flatnonzero(np.diff(numbers) != 1)
    if len(gaps):
        raise ReleaseError(f"{where}: frames not consecutive at row {gaps[0] + 1} "
                           f"(frame{numbers[gaps[0]]:04d} then frame{numbers[gaps[0] + 1]:04d}); the release "
                           "treats rows as consecutive 15-fps frames")
    t0, q0 = POSE_COLUMNS[poses]
    centers, quats = values[:, t0 - 1:t0 + 2], values[:, q0 - 1:q0 + 3]
    bad = np.flatnonzero(~np.isfinite(np.c_[centers, quats]).all(1))
    if len(bad):
        raise ReleaseError(f"{where}: NaN or infinite {poses} pose at row {bad[0]} ({names[bad[0]]})")
    norms = np.linalg.norm(quats, axis=1)
    off = np.flatnonzero(np.abs(norms - 1) > 1e-2)
    if len(off):
        raise ReleaseError(f"{where}: row {off[0]} ({names[off[0]]}): quaternion norm {norms[off[0]]:.4g}, not a rotation")
    try:
        scale = unit_scale(centers)
    except StaticPath as exc:
        raise ReleaseError(f"{where}: {exc}") from None
    steps = speeds(centers)
    mean_step = 1.0 / scale
    positions, rel_q, v, w = normalized_path(centers, quats, scale)

    n = len(numbers)
    trajectory_id = trajectory_id_of(entry.video_id, scene, recons)
    video_times = scene_start + (numbers - 1) / FPS
    image_frames = np.arange(0, n, PER_IMAGE)
    t = np.arange(n) / FPS
    # images are not in the release: null until the videos are fetched (sources.txt)
    frames = frame_table(trajectory_id, positions, rel_q, v, w, video_times, PER_IMAGE)
    write_tum(tum_dir / f"{trajectory_id}.txt", t, positions, rel_q,
              f"normalised: first frame at the origin, mean speed 1/frame; DVGFormer release {where} ({poses})")

    focal = None
    colmap = f"scene{scene}-recons{recons}-colmap"
    group = h5[entry.video_id]
    if colmap in group and "cameras.bin" in group[colmap]:
        try:
            focal = colmap_focal(file_bytes(group[colmap]["cameras.bin"], f"{entry.video_id}/{colmap}/cameras.bin"),
                                 f"{entry.video_id}/{colmap}/cameras.bin")
        except ReleaseError as exc:
            problems.append({"trajectory": where, "severity": "warning", "error": f"{exc}: focal_px left null"})
    row = {"trajectory_id": trajectory_id, "clip_id": f"{entry.video_id}/scene{scene}",
           "video_id": our_video_id(entry.video_id), "start_time_s": float(video_times[0]),
           "trajectory_duration_s": n / FPS, "num_frames": n, "num_images": len(image_frames), "scale": scale,
           "ukf_score": None,  # the release keeps a 0/1 flag in the file name, not the filter's distance
           "max_speed_ratio": float(steps.max() / mean_step), "fpv": video.fpv, "preset": None,
           "registered_fraction": None, "reproj_error": None, "focal_px": focal,
           "width": video.width, "height": video.height, "source": SOURCE}
    provenance = {"trajectory_id": trajectory_id, "release": where, "youtube_id": entry.video_id,
                  "coord_multiplier": multiplier}
    return frames, row, provenance


# -- parts, resumable ------------------------------------------------------------------------
def write_part(h5, entries: list[Entry], poses: str, final: Path) -> dict:
    """Convert ``entries`` into the part folder ``final`` (written under a temporary name
    and renamed). Returns the part's counts."""
    tmp = final.with_name(f".tmp-{final.name}-{uuid.uuid4().hex[:8]}")
    (tmp / "tum").mkdir(parents=True)
    tables, rows, provenance, problems, videos = [], [], [], [], {}
    for entry in entries:
        try:
            if entry.video_id not in videos:
                videos[entry.video_id] = read_video(h5, entry.video_id, problems)
            table, row, extra = convert_trajectory(h5, entry, videos[entry.video_id], poses, tmp / "tum", problems)
        except ReleaseError as exc:
            problems.append({"trajectory": entry.path, "severity": "error", "error": str(exc)})
            continue
        except Exception as exc:  # an unreadable member (h5py OSError, …): this trajectory only
            problems.append({"trajectory": entry.path, "severity": "error", "error": f"{type(exc).__name__}: {exc}"})
            continue
        tables.append(table)
        rows.append(row)
        provenance.append(extra)
    if tables:
        pq.write_table(pa.concat_tables(tables), tmp / "frames.parquet")
    pq.write_table(pa.Table.from_pylist(rows, schema=BASE_TRAJECTORY_SCHEMA), tmp / "trajectories.parquet")
    atomic_write_bytes(tmp / "part.json", json.dumps({"provenance": provenance, "problems": problems}).encode())
    os.replace(tmp, final)  # the part is whole or absent
    return {"trajectories": len(rows), "problems": len(problems)}


def import_key(h5_path: Path, poses: str, limit: int | None) -> str:
    st = h5_path.stat()
    return sha256_json({"import": IMPORT_VERSION, "h5": str(h5_path.resolve()), "size": st.st_size,
                        "mtime_ns": st.st_mtime_ns, "poses": poses, "limit": limit})


# -- the manifest's statistics, streamed over the parts ------------------------------------
def streaming_statistics(frame_files: list[Path], trajectories: pa.Table) -> dict:
    """``dataset.export.dataset_statistics``, reading one part's motion columns at a
    time (mean/std by Chan's pairwise merge) instead of every frame at once: the
    per-trajectory keys are its own (it gets no frames), the per-frame ones streamed here."""
    count, mean, m2, frames = 0, np.zeros(6), np.zeros(6), 0
    speed, angular = [], []
    steps = interpolated_steps = 0
    for path in frame_files:
        table = pq.read_table(path, columns=[*MOTION_COLUMNS, "interpolated"])
        frames += table.num_rows
        m = np.stack([table[c].to_numpy(zero_copy_only=False).astype(float) for c in MOTION_COLUMNS], 1)
        # measured steps only, as dataset_statistics (a step touching an interpolated frame is out)
        flags = table["interpolated"].fill_null(False).to_numpy(zero_copy_only=False).astype(bool)
        touches, has_motion = flags | np.r_[flags[1:], False], ~np.isnan(m).any(1)
        steps += int((has_motion & ~touches).sum())
        interpolated_steps += int((has_motion & touches).sum())
        m = m[has_motion & ~touches]
        if not len(m):
            continue
        n_b, mean_b = len(m), m.mean(0)
        delta, total = mean_b - mean, count + n_b
        m2 = m2 + ((m - mean_b) ** 2).sum(0) + delta ** 2 * count * n_b / total
        mean, count = mean + delta * n_b / total, total
        speed.append(np.linalg.norm(m[:, :3], axis=1))
        angular.append(np.degrees(np.linalg.norm(m[:, 3:], axis=1)))
    stats = dataset_statistics(trajectories, [])
    stats["frames"] = frames
    if frames:
        stats["motion_steps"], stats["motion_steps_interpolated"] = steps, interpolated_steps
    if count:
        stats["motion_columns"] = list(MOTION_COLUMNS)
        stats["motion_mean"] = mean.tolist()
        stats["motion_std"] = np.sqrt(m2 / count).tolist()
        stats["speed_per_frame"] = _quantiles(np.concatenate(speed))
        stats["angular_speed_deg_per_frame"] = _quantiles(np.concatenate(angular))
    return json.loads(json.dumps(stats, default=float))


# -- the whole import ------------------------------------------------------------------------
def _link_or_copy(src: Path, dst: Path) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def import_release(h5_path: str | Path, workdir: str | Path, limit: int | None = None,
                   poses: str = "smoothed", log=print, force: bool = False) -> dict:
    """Import the release's HDF5 into ``workdir/dataset``; returns a summary (counts,
    skipped, problems). Problems of single trajectories never stop the import: each is
    listed with its cause in ``dataset/problems.json``. A file that yields no trajectory
    is an error (``force``: publish the empty dataset anyway), and so is a
    ``workdir/dataset`` that no export wrote."""
    try:
        import h5py
    except ImportError:
        raise ValueError("pipeline import-release needs h5py: pip install h5py") from None
    from pipeline.lock import RunLock

    if poses not in POSE_COLUMNS:
        raise ValueError(f"--poses {poses!r}: choose {' or '.join(POSE_COLUMNS)}")
    if limit is not None and limit < 1:
        raise ValueError(f"--limit {limit}: must be at least 1")
    h5_path, workdir = Path(h5_path), Path(workdir)
    if not h5_path.is_file():
        raise FileNotFoundError(f"{h5_path}: no such file (the release's dataset_full.h5 / dataset_mini.h5)")
    try:
        h5 = h5py.File(h5_path, "r")
    except OSError as exc:
        raise ValueError(f"{h5_path}: cannot open it as an HDF5 file ({exc})") from None
    check_export_target(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    with h5, RunLock(workdir):
        key = import_key(h5_path, poses, limit)
        version = sha256_json({"export": EXPORT_VERSION, "release_import": key})[:32]
        link = workdir / "dataset"
        if link.is_symlink() and (link / "VERSION").is_file() and (link / "VERSION").read_text().strip() == version:
            log(f"{link} is already this import ({version})")
            return json.loads((link / "import.json").read_text())
        entries, skipped = list_entries(h5)
        if limit is not None:
            entries = entries[:limit]
        if not entries and not force:
            present = export_trajectories(workdir)
            raise ValueError(f"{h5_path}: no trajectories to import (no scene groups with poses; skipped: "
                             f"{dict(skipped) or 'none'}); {link} is left as it was"
                             + (f" ({present} trajectories)" if present else "") + "; --force publishes an empty "
                             "dataset")
        work = workdir / ".release-import" / key[:16]
        work.mkdir(parents=True, exist_ok=True)
        for stale in work.glob(".tmp-*"):  # left by a killed run
            shutil.rmtree(stale, ignore_errors=True)
        parts = [entries[i:i + TRAJECTORIES_PER_PART] for i in range(0, len(entries), TRAJECTORIES_PER_PART)]
        reused = 0
        for p, part_entries in enumerate(parts):
            folder = work / f"part-{p:05d}"
            if folder.is_dir():
                reused += 1
                continue
            counts = write_part(h5, part_entries, poses, folder)
            log(f"part {p + 1}/{len(parts)}: {counts['trajectories']} trajectories, {counts['problems']} problem(s)")

        store = workdir / ".datasets"
        store.mkdir(exist_ok=True)
        for stale in store.glob(".tmp-*"):
            shutil.rmtree(stale, ignore_errors=True)
        tmp = store / f".tmp-{uuid.uuid4().hex[:8]}"
        (tmp / "frames").mkdir(parents=True)
        (tmp / "tum").mkdir()
        tables, provenance, problems, frame_files = [], [], [], []
        for p in range(len(parts)):
            folder = work / f"part-{p:05d}"
            if (folder / "frames.parquet").is_file():
                target = tmp / "frames" / f"part-{len(frame_files):05d}.parquet"
                _link_or_copy(folder / "frames.parquet", target)
                frame_files.append(target)
            for tum in (folder / "tum").iterdir():
                _link_or_copy(tum, tmp / "tum" / tum.name)
            tables.append(pq.read_table(folder / "trajectories.parquet"))
            meta = json.loads((folder / "part.json").read_text())
            provenance += meta["provenance"]
            problems += meta["problems"]
        trajectories = (pa.concat_tables(tables) if tables else BASE_TRAJECTORY_SCHEMA.empty_table()).sort_by("trajectory_id")
        pq.write_table(trajectories, tmp / "trajectories.parquet")
        stats = streaming_statistics(frame_files, trajectories)
        errors = sum(1 for p in problems if p["severity"] == "error")
        stats.update({**image_info(PER_IMAGE), "source": SOURCE, "images_missing": stats["images"], "problems": errors,
                      "warnings": len(problems) - errors})
        youtube_ids = sorted({p["youtube_id"] for p in provenance})
        sources = ("# YouTube videos of the DVGFormer release's trajectories in this manifest, one per video:\n"
                   "# `pipeline run --source THIS_FILE --workdir W2` downloads them with the scrape stage\n"
                   + "".join(youtube_url(v) + "\n" for v in youtube_ids))
        summary = {"dataset": str(link), "version": version, "release": str(h5_path), "poses": poses,
                   "limit": limit, "trajectories": trajectories.num_rows, "videos": len(youtube_ids),
                   "skipped": dict(skipped), "problems": errors, "warnings": len(problems) - errors,
                   "first_problems": problems[:5], "parts": len(parts), "parts_reused": reused,
                   "images": "missing: re-download the videos listed in sources.txt",
                   "sources": str(workdir / "release-sources.txt")}
        atomic_write_bytes(tmp / "stats.json", json.dumps(stats, indent=1).encode())
        atomic_write_bytes(tmp / "problems.json", json.dumps(problems, indent=1).encode())
        atomic_write_bytes(tmp / "items.json", json.dumps({"release_import": {**summary, "key": key},
                                                           "trajectories": provenance}).encode())
        atomic_write_bytes(tmp / "import.json", json.dumps(summary, indent=1).encode())
        atomic_write_bytes(tmp / "sources.txt", sources.encode())
        atomic_write_bytes(tmp / "VERSION", (version + "\n").encode())
        # outside the versioned folder too: a later export in W replaces .datasets/<version>
        atomic_write_bytes(workdir / "release-sources.txt", sources.encode())
        publish_export(tmp, workdir, version)
        shutil.rmtree(workdir / ".release-import", ignore_errors=True)  # its files live on as hard links
        log(f"dataset: {trajectories.num_rows} trajectories of {len(youtube_ids)} videos, {stats['hours']:.3f} h, "
            f"{errors} problem(s) → {link} (images missing: sources in {workdir / 'release-sources.txt'})")
        return summary


# -- the command -------------------------------------------------------------------------------
def add_parsers(sub) -> None:
    p = sub.add_parser("import-release", help="the DVGFormer release's DroneMotion-99k HDF5 → WORKDIR/dataset",
                       description="Convert the authors' dataset_full.h5 (or dataset_mini.h5) into our final "
                                   "manifest: poses, 15-fps motions, video ids and time ranges, source = "
                                   "'release'. Images are not in the release: WORKDIR/release-sources.txt lists "
                                   "the videos for `pipeline run` to download again. Resumable; the HDF5 file "
                                   "is only read.")
    p.add_argument("dataset_h5", metavar="DATASET_H5", help="the release's HDF5 file")
    p.add_argument("--workdir", required=True, help="the export goes to WORKDIR/dataset")
    p.add_argument("--limit", type=int, default=None, help="import only the first N trajectories (sorted by video)")
    p.add_argument("--poses", choices=sorted(POSE_COLUMNS), default="smoothed",
                   help="smoothed: the filter's estimate, what the release trains on (default); "
                        "measured: the reconstruction's own poses")
    p.add_argument("--force", action="store_true",
                   help="publish even a file with no trajectory (it replaces WORKDIR/dataset with an empty one)")
    p.set_defaults(func=cmd_import_release)


def cmd_import_release(args) -> int:
    summary = import_release(args.dataset_h5, args.workdir, limit=args.limit, poses=args.poses,
                             log=lambda m: print(m, file=sys.stderr), force=args.force)
    print(json.dumps(summary, indent=1))
    return 0
