"""Camera paths as files: TUM text (what ``evo`` reads) and COLMAP model folders.

COLMAP models are parsed directly (``images.bin`` or ``images.txt``, the format COLMAP
documents), so reading a path needs no COLMAP install.
"""
from __future__ import annotations

import os
import re
import struct
from pathlib import Path

import numpy as np

from poses.quaternion import camera_from_colmap


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """TUM text (``t x y z qx qy qz qw``, camera→world; extra columns ignored) →
    times, centres, (w, x, y, z) quaternions, sorted by time. Errors name file and line."""
    rows = []
    for number, line in enumerate(Path(path).read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        try:
            values = [float(v) for v in parts[:8]]
        except ValueError:
            raise ValueError(f"{path}:{number}: not a TUM line (t x y z qx qy qz qw): {line[:60]!r}") from None
        if len(values) < 8:
            raise ValueError(f"{path}:{number}: expected 8 columns, got {len(parts)}")
        if not np.all(np.isfinite(values)):
            raise ValueError(f"{path}:{number}: NaN or infinite value in pose {len(rows)}")
        rows.append(values)
    if not rows:
        raise ValueError(f"{path}: no poses")
    a = np.array(rows)
    a = a[np.argsort(a[:, 0], kind="stable")]
    return a[:, 0], a[:, 1:4], a[:, [7, 4, 5, 6]]


def write_tum(path: str | Path, times, centers, quats, header: str = "camera→world") -> None:
    """TUM text from times, centres and (w, x, y, z) camera→world quaternions. Written to
    a temporary name and renamed, so a reader never sees half a file."""
    lines = [f"# t x y z qx qy qz qw  ({header})"]
    for t, c, q in zip(np.asarray(times, float), np.asarray(centers, float), np.asarray(quats, float)):
        lines.append(f"{t:.6f} {c[0]:.6f} {c[1]:.6f} {c[2]:.6f} {q[1]:.8f} {q[2]:.8f} {q[3]:.8f} {q[0]:.8f}")
    path = Path(path)
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    tmp.write_text("\n".join(lines) + "\n")
    os.replace(tmp, path)


def read_colmap_images(folder: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Image name → world→camera ``(qvec (w,x,y,z), tvec)`` of a COLMAP model folder."""
    folder = Path(folder)
    if (folder / "images.bin").is_file():
        return _images_bin(folder / "images.bin")
    if (folder / "images.txt").is_file():
        return _images_txt(folder / "images.txt")
    raise FileNotFoundError(f"{folder}: not a COLMAP model (no images.bin or images.txt)")


def _images_bin(path: Path) -> dict:
    data = path.read_bytes()
    out, offset = {}, 8
    try:
        (count,) = struct.unpack_from("<Q", data, 0)
        for _ in range(count):
            values = struct.unpack_from("<I7dI", data, offset)
            offset += struct.calcsize("<I7dI")
            end = data.index(b"\x00", offset)
            name = data[offset:end].decode("utf-8")
            offset = end + 1
            (points,) = struct.unpack_from("<Q", data, offset)
            offset += 8 + points * 24  # x, y (double) and point3D_id (int64) per point
            out[name] = (np.array(values[1:5]), np.array(values[5:8]))
    except (struct.error, ValueError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: truncated or not a COLMAP images.bin ({exc})") from None
    return out


def _images_txt(path: Path) -> dict:
    out = {}
    lines = [ln for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    for number, line in enumerate(lines[0::2], 1):  # every pose line is followed by its 2D points
        parts = line.split()
        try:
            values = [float(v) for v in parts[1:8]]
            name = parts[9]
        except (ValueError, IndexError):
            raise ValueError(f"{path}: image {number}: not a COLMAP image line: {line[:60]!r}") from None
        out[name] = (np.array(values[:4]), np.array(values[4:7]))
    return out


def read_colmap_model(folder: str | Path, fps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Registered images of a COLMAP model in name order, one frame each at ``fps`` (a
    name's trailing number is its frame index when every name has one) → times, centres,
    camera→world quaternions."""
    images = read_colmap_images(folder)
    if not images:
        raise ValueError(f"{folder}: no registered images")
    names = sorted(images)
    numbers = [re.findall(r"\d+", Path(n).stem) for n in names]
    index = (np.array([int(n[-1]) for n in numbers], float) if all(numbers)
             else np.arange(len(names), dtype=float))
    order = np.argsort(index, kind="stable")
    q_w2c = np.array([images[names[i]][0] for i in order])
    t_w2c = np.array([images[names[i]][1] for i in order])
    centers, quats = camera_from_colmap(q_w2c, t_w2c)
    if not np.all(np.isfinite(centers)) or not np.all(np.isfinite(quats)):
        bad = int(np.flatnonzero(~np.isfinite(np.c_[centers, quats]).all(1))[0])
        raise ValueError(f"{folder}: NaN or infinite value in pose {bad}")
    return (index[order] - index[order][0]) / fps, centers, quats


# -- the per-frame trajectory table the sfm stage writes ----------------------------------
def trajectory_schema():
    """One row per 15-fps frame of a clip: ``frame, t`` (seconds in the video),
    ``video_frame``, ``registered`` (SfM gave the pose), ``interpolated`` (between
    registered neighbours), world→camera ``qw qx qy qz tx ty tz`` (COLMAP's convention)
    and the camera centre ``cx cy cz``; pose columns are null in gaps. ``pose_source``
    says how a registered pose was measured: ``map`` (reconstructed by the mapper),
    ``flow`` / ``sift`` (localised in the map from the map's points followed by optical
    flow / from SIFT matches), ``rotation`` (turned, in a rotation-only map), ``truth`` (a
    rendered clip's true pose); null when not registered."""
    import pyarrow as pa

    return pa.schema([
        ("frame", pa.int32()), ("t", pa.float64()), ("video_frame", pa.int64()),
        ("registered", pa.bool_()), ("interpolated", pa.bool_()),
        *[(c, pa.float64()) for c in ("qw", "qx", "qy", "qz", "tx", "ty", "tz", "cx", "cy", "cz")],
        ("pose_source", pa.string()),
    ])


def read_trajectory_table(path: str | Path) -> dict[str, np.ndarray]:
    """The table as arrays: ``t``, ``frame``, ``video_frame``, ``has_pose``,
    ``interpolated``, ``centers`` (N, 3) and camera→world ``quats`` (N, 4) (NaN in gaps)."""
    import pyarrow.parquet as pq

    table = pq.read_table(path)
    col = lambda name: table[name].to_numpy(zero_copy_only=False)  # noqa: E731
    q_w2c = np.stack([np.asarray(col(c), float) for c in ("qw", "qx", "qy", "qz")], 1)
    centers = np.stack([np.asarray(col(c), float) for c in ("cx", "cy", "cz")], 1)
    return {"t": np.asarray(col("t"), float), "frame": np.asarray(col("frame")),
            "video_frame": np.asarray(col("video_frame")),
            "has_pose": ~np.isnan(q_w2c).any(1),
            "interpolated": np.asarray(table["interpolated"].fill_null(False).to_numpy(zero_copy_only=False), bool),
            "centers": centers, "quats": q_w2c * np.array([1.0, -1.0, -1.0, -1.0])}


# -- a gap-free path on an exact frame grid (what the ukf-score stage writes) ---------------
PATH_COLUMNS = ("t", "x", "y", "z", "qw", "qx", "qy", "qz", "interpolated")
"""``t``: seconds in the video; ``x y z``: camera centre; ``q``: camera→world;
``interpolated``: the pose was not registered by SfM itself."""


def write_path_table(path: str | Path, times, centers, quats, interpolated) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    centers, quats = np.asarray(centers, float), np.asarray(quats, float)
    table = pa.table({"t": np.asarray(times, float), "x": centers[:, 0], "y": centers[:, 1],
                      "z": centers[:, 2], "qw": quats[:, 0], "qx": quats[:, 1], "qy": quats[:, 2],
                      "qz": quats[:, 3], "interpolated": np.asarray(interpolated, bool)})
    pq.write_table(table, path)


def read_path_table(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """times, centres (N, 3), camera→world quaternions (N, 4), interpolated flags."""
    import pyarrow.parquet as pq

    table = pq.read_table(path, columns=list(PATH_COLUMNS))
    col = lambda name: table[name].to_numpy()  # noqa: E731
    return (col("t"), np.stack([col(c) for c in ("x", "y", "z")], 1),
            np.stack([col(c) for c in ("qw", "qx", "qy", "qz")], 1), col("interpolated").astype(bool))
