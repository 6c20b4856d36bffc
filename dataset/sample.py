"""A camera path → the training sample (SPEC §1 conventions, ``poses.path``).

- poses relative to the first frame (``t' = R0ᵀ (C − C0)``, ``q' = q0⁻¹ ⊗ q``), scaled so
  that the mean camera speed is 1 unit per 15-fps frame (``unit_scale``; a camera that
  does not move has no such scale: ``StaticPath``);
- motions ``(v, ω)`` at 15 fps in the local frame of the current pose, one per frame (the
  last frame has none);
- an image every ``motions_per_image`` frames.

Every writer of a final manifest (normalize, ``pipeline synth``, the release import, the
test fixtures) builds its frame table here, so the table has one shape everywhere.
"""
from __future__ import annotations

import numpy as np
import pyarrow as pa

from dataset.schema import DEPTH_COLUMNS, FRAME_SCHEMA, MOTION_COLUMNS
from poses import FPS
from poses.path import motions, relative_to_first, speeds


class StaticPath(ValueError):
    """The camera centre does not move: there is no speed to normalise by."""


def unit_scale(centers: np.ndarray) -> float:
    """1 / the mean step of a path (so that the scaled mean speed is 1 per frame)."""
    centers = np.asarray(centers, float)
    mean = float(speeds(centers).mean())
    if mean <= 1e-12 * max(1.0, float(np.abs(centers).max())):
        raise StaticPath("static: the camera centre does not move")
    return 1.0 / mean


def normalized_path(centers: np.ndarray, quats: np.ndarray, scale: float):
    """(positions, quats) relative to the first frame, positions × ``scale``, and the local
    motions (v, ω) of its steps."""
    positions, rel_q = relative_to_first(centers, quats)
    positions = positions * scale
    v, w = motions(positions, rel_q)
    return positions, rel_q, v, w


def image_frames(n: int, motions_per_image: int) -> np.ndarray:
    return np.arange(0, n, motions_per_image)


def frame_table(trajectory_id: str, positions: np.ndarray, quats: np.ndarray, v: np.ndarray, w: np.ndarray,
                video_times, motions_per_image: int, images: dict | None = None, interpolated=None,
                depth: dict | None = None) -> pa.Table:
    """The frames of one trajectory (``FRAME_SCHEMA``, plus ``DEPTH_COLUMNS`` when ``depth``
    is given). ``images`` / ``depth``: frame → (sha256, relative path) of the stored file;
    None leaves the image columns null (a release import: images come later)."""
    n = len(positions)
    motion = np.full((n, len(MOTION_COLUMNS)), np.nan)
    motion[:-1] = np.c_[v, w]  # the last frame has no motion to a next one
    shown = image_frames(n, motions_per_image)
    image_index = np.full(n, -1)
    image_index[shown] = np.arange(len(shown))
    images = images or {}

    def refs(store: dict, k: int):
        return pa.array([store[i][k] if i in store else None for i in range(n)], pa.string())

    columns = {
        "trajectory_id": pa.array([trajectory_id] * n), "frame": pa.array(np.arange(n), pa.int32()),
        "t": np.arange(n) / FPS, "video_time_s": np.asarray(video_times, float),
        **{c: positions[:, k] for k, c in enumerate("xyz")},
        **{c: quats[:, k] for k, c in enumerate(("qw", "qx", "qy", "qz"))},
        **{c: pa.array(motion[:, k], pa.float64(), mask=np.isnan(motion[:, k])) for k, c in enumerate(MOTION_COLUMNS)},
        "interpolated": np.zeros(n, bool) if interpolated is None else np.asarray(interpolated, bool),
        "image_index": pa.array(image_index, pa.int32(), mask=image_index < 0),
        "image_sha256": refs(images, 0), "image_path": refs(images, 1),
    }
    schema = FRAME_SCHEMA
    if depth is not None:
        columns.update({DEPTH_COLUMNS[0]: refs(depth, 0), DEPTH_COLUMNS[1]: refs(depth, 1)})
        schema = pa.schema([*FRAME_SCHEMA, *[(c, pa.string()) for c in DEPTH_COLUMNS]])
    return pa.Table.from_pydict(columns, schema=schema)
