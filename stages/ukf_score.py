"""ukf-score: a reconstruction → its longest gap-free path on an exact 15-fps grid, and the
measurements the quality rules look at (speeds, UKF score).

The sfm rows hold the video frame nearest each 1/15-s tick, so a 24-fps video gives steps
of 2/24 and 1/24 s in turn: ±25 % speed jitter that looks like a bad path to the UKF
(measured: demo scores 0.20 → 0.02). The path is therefore resampled to an exact grid by
the frames' own times first. The resampled segment is written (``segment.parquet``,
``poses.io.PATH_COLUMNS``) for normalize to use as it is.

The key holds the noise model, not the threshold: a new threshold re-runs ukf-threshold
(the rules alone), never this filter. See ``quality.rules`` for the score.
"""
from __future__ import annotations

import pyarrow as pa

from manifests.hashing import sha256_file
from pipeline.stage import Context, Result, Stage, fail, ok
from poses import FPS
from poses.io import read_trajectory_table, write_path_table
from poses.path import grid_segment
from quality.observability import MEASURES as OBSERVABILITY_MEASURES
from quality.rules import ScoreParams, measure_path


class UkfScore(Stage):
    name = "ukf-score"
    upstream = "sfm"
    code_version = "2"
    Params = ScoreParams
    libraries = ("filterpy",)
    carry = ("video_id", "title", "video_path", "width", "height", "clip_id", "start_s",
             "duration_s", "preset", "sfm_rung", "registered_fraction", "interpolated_share", "reproj_error",
             "focal_px", *OBSERVABILITY_MEASURES)  # parallax numbers, for ukf-threshold's observability rule
    columns = {
        "segment_start": pa.int32(), "segment_frames": pa.int32(), "segment_duration_s": pa.float64(),
        "segment_path": pa.string(), "segment_sha256": pa.string(), "static": pa.bool_(),
        "scale": pa.float64(), "mean_speed": pa.float64(), "max_speed_ratio": pa.float64(),
        "ukf_score": pa.float64(), "ukf_worst_frame": pa.int32(), "ukf_mean_distance": pa.float64(),
        "ukf_rotation_deviation_deg": pa.float64(),
    }
    unversioned = frozenset({"segment_path"})

    def process(self, row: dict, params: ScoreParams, ctx: Context) -> Result:
        try:
            table = read_trajectory_table(row["trajectory_path"])
        except (OSError, KeyError, pa.ArrowInvalid) as exc:
            return fail(type(exc).__name__, f"{row.get('clip_id')}: cannot read trajectory "
                                            f"{row.get('trajectory_path')}: {exc}")
        a, times, centers, quats, interpolated = grid_segment(table, FPS)
        try:
            measured = measure_path(centers, quats, params)
        except ValueError as exc:
            return fail("ValueError", f"{row.get('clip_id')}: {row['trajectory_path']}: {exc}")
        segment = ctx.staging_dir() / "segment.parquet"
        write_path_table(segment, times, centers, quats, interpolated)
        return ok([{"segment_start": a, "segment_frames": len(times),
                    "segment_duration_s": len(times) / FPS,
                    "segment_path": str(ctx.output_dir / "segment.parquet"),
                    "segment_sha256": sha256_file(segment), "static": measured["static"],
                    "scale": measured["scale"], "mean_speed": measured["mean_speed"],
                    "max_speed_ratio": measured["max_speed_ratio"], "ukf_score": measured["score"],
                    "ukf_worst_frame": measured["worst_frame"],
                    "ukf_mean_distance": measured["mean_distance"],
                    "ukf_rotation_deviation_deg": measured["rotation_deviation_deg"]}])
