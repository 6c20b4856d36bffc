"""ukf-threshold: keep the reconstructions whose camera moves like a real camera.

Rules, in order (the paper's §"Reconstruction filtering"); the first that fails is the
drop reason:

1. ``too short``: fewer than ``min_frames`` (15) consecutive registered 15-fps frames.
   A clip with gaps keeps its longest gap-free run (its frame range is in the row),
   resampled to an exact 15-fps grid by the frames' own times (``uniform_path``).
2. ``static``: no camera motion to normalise by.
3. ``speed burst``: after scaling so the mean per-frame camera speed is 1, the largest
   speed exceeds ``max_speed_ratio`` (3) × the mean.
4. ``ukf score``: the UKF/RTS-smoothed path (``stages.ukf``) is more than ``threshold``
   (0.2 normalised units, i.e. a fifth of the mean per-frame displacement) away from an
   original camera centre at some frame.

The score is computed whenever the path has three or more frames, also for rows that an
earlier rule drops, so calibration and the annotator see every reconstruction's score. It
does not depend on the threshold or the rule limits and is cached per reconstruction and
noise model (``WORKDIR/cache/ukf-threshold/``): after `pipeline calibrate` the stage's
items re-run, but the filter does not.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass

import numpy as np
import pyarrow as pa

from manifests.hashing import sha256_json
from manifests.store import atomic_write_bytes
from pipeline.stage import Context, Result, Stage, fail, ok
from stages.motion import resample, speeds
from stages.sfm import Sfm
from stages.ukf import NoiseModel, score_path


@dataclass
class UkfThresholdParams:
    threshold: float = 0.2
    """Drop a path whose largest distance from its UKF-smoothed path exceeds this (in mean
    per-frame displacements). Set by `pipeline calibrate` from labeled reconstructions."""
    min_frames: int = 15
    """Shortest accepted run of consecutive registered frames (15 = 1 s at 15 fps)."""
    max_speed_ratio: float = 3.0
    """Drop a path whose fastest frame-to-frame speed exceeds this multiple of its mean."""
    position_noise: float = 0.05
    """UKF measurement noise of a camera centre (normalised units)."""
    rotation_noise: float = 0.005
    """UKF measurement noise of each quaternion component."""
    acceleration_noise: float = 0.08
    """UKF process noise: change of velocity per frame (normalised units). Chosen on the
    EuRoC / UZH-FPV windows (tests/test_ukf.py): all clean windows score ≤ 0.15."""
    angular_acceleration_noise: float = 0.005
    """UKF process noise: change of angular velocity per frame (radians)."""
    engine: str = "fast"
    """``fast`` (filterpy's UKF equations on whole sigma-point arrays) or ``filterpy`` (its
    per-point loop, ~25× slower, same numbers)."""

    def noise(self) -> NoiseModel:
        return NoiseModel(self.position_noise, self.rotation_noise, self.acceleration_noise,
                          self.angular_acceleration_noise)


def measure_path(centers: np.ndarray, quats: np.ndarray, noise: NoiseModel, engine: str = "fast") -> dict:
    """Speeds and UKF score of one gap-free 15-fps path: what the rules look at. It does
    not depend on the threshold, so the stage caches it (re-thresholding is cheap)."""
    centers = np.asarray(centers, float)
    out = {"frames": len(centers), "static": False, "scale": None, "mean_speed": None,
           "max_speed_ratio": None, "score": None, "worst_frame": None, "mean_distance": None,
           "rotation_deviation_deg": None}
    if len(centers) < 3:
        return out
    step = speeds(centers)
    mean = float(step.mean())
    if not np.isfinite(mean) or mean <= 1e-12 * max(1.0, float(np.abs(centers).max())):
        out["static"] = True
        return out
    scored = score_path((centers - centers[0]) / mean, quats, noise, engine)
    out.update(scale=1.0 / mean, mean_speed=mean, max_speed_ratio=float(step.max() / mean),
               score=scored["score"], worst_frame=scored["worst_frame"],
               mean_distance=scored["mean_distance"],
               rotation_deviation_deg=scored["rotation_deviation_deg"])
    return out


def apply_rules(measured: dict, params: UkfThresholdParams) -> dict:
    """The verdict (``keep`` / ``drop``) and, for a drop, the first rule that fails."""
    out = {**measured, "verdict": "keep", "rule": None, "reason": None}

    def dropped(rule, reason):
        out.update(verdict="drop", rule=rule, reason=reason)
        return out

    n = measured["frames"]
    if n < max(params.min_frames, 3):
        return dropped("too short", f"too short: {n} frames < {params.min_frames}")
    if measured["static"]:
        return dropped("static", "static: the camera centre does not move")
    ratio = measured["max_speed_ratio"]
    if ratio > params.max_speed_ratio:
        return dropped("speed burst", f"speed burst: max speed {ratio:.2f} × mean > {params.max_speed_ratio}")
    if measured["score"] > params.threshold:
        return dropped("ukf score", f"ukf score {measured['score']:.3f} > {params.threshold} "
                                    f"(worst at frame {measured['worst_frame']})")
    return out


def evaluate_path(centers: np.ndarray, quats: np.ndarray, params: UkfThresholdParams) -> dict:
    """Rules and score for one gap-free 15-fps path: verdict ``keep``/``drop`` and why."""
    return apply_rules(measure_path(centers, quats, params.noise(), params.engine), params)


def longest_registered_run(table: pa.Table) -> tuple[int, int]:
    """[start, end) row range of the longest run of rows that have a pose."""
    has_pose = ~np.asarray(table["qw"].is_null().to_numpy(zero_copy_only=False))
    best, start = (0, 0), None
    for i, flag in enumerate(list(has_pose) + [False]):
        if flag and start is None:
            start = i
        elif not flag and start is not None:
            if i - start > best[1] - best[0]:
                best = (start, i)
            start = None
    return best


def load_segment(trajectory_path: str) -> tuple[pa.Table, int, int]:
    import pyarrow.parquet as pq

    table = pq.read_table(trajectory_path)
    a, b = longest_registered_run(table)
    return table, a, b


def path_arrays(table: pa.Table, a: int, b: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame times, camera centres and camera→world quaternions of rows [a, b)."""
    part = table.slice(a, b - a)
    centers = np.stack([part[c].to_numpy() for c in ("cx", "cy", "cz")], 1)
    # stored world→camera; the path uses camera→world: the conjugate
    quats = np.stack([part["qw"].to_numpy(), -part["qx"].to_numpy(), -part["qy"].to_numpy(),
                      -part["qz"].to_numpy()], 1)
    return part["t"].to_numpy(), centers, quats


def uniform_path(table: pa.Table, a: int, b: int, fps: float = 15.0):
    """The segment on an exact 1/fps grid. The sfm rows hold the video frame nearest each
    tick, so a 24-fps video gives steps of 2/24 and 1/24 s in turn: ±25 % speed jitter
    that looks like a bad path to the UKF (measured: demo scores 0.20 → 0.02)."""
    times, centers, quats = path_arrays(table, a, b)
    if len(times) < 2:
        return times, centers, quats
    return resample(times, centers, quats, fps, max_gap_s=float("inf"))


class UkfThreshold(Stage):
    name = "ukf-threshold"
    upstream = "sfm"
    code_version = "2"  # 2: paths resampled to an exact 15-fps grid
    Params = UkfThresholdParams
    libraries = ("filterpy",)
    columns = {
        **Sfm.columns,
        "segment_start": pa.int32(), "segment_frames": pa.int32(), "segment_duration_s": pa.float64(),
        "scale": pa.float64(), "mean_speed": pa.float64(), "max_speed_ratio": pa.float64(),
        "ukf_score": pa.float64(), "ukf_worst_frame": pa.int32(), "ukf_mean_distance": pa.float64(),
        "ukf_rotation_deviation_deg": pa.float64(), "drop_rule": pa.string(),
    }

    def process(self, row: dict, params: UkfThresholdParams, ctx: Context) -> Result:
        clip = {k: row.get(k) for k in Sfm.columns}
        try:
            table, a, b = load_segment(row["trajectory_path"])
        except (OSError, KeyError, pa.ArrowInvalid) as exc:
            return fail(type(exc).__name__, f"{row.get('clip_id')}: cannot read trajectory "
                                            f"{row.get('trajectory_path')}: {exc}")
        times, centers, quats = uniform_path(table, a, b)
        result = apply_rules(self.measure_cached(row, centers, quats, params, ctx), params)
        payload = {**clip, "segment_start": a, "segment_frames": b - a,
                   "segment_duration_s": len(times) / 15.0,
                   "scale": result["scale"], "mean_speed": result["mean_speed"],
                   "max_speed_ratio": result["max_speed_ratio"], "ukf_score": result["score"],
                   "ukf_worst_frame": result.get("worst_frame"),
                   "ukf_mean_distance": result.get("mean_distance"),
                   "ukf_rotation_deviation_deg": result.get("rotation_deviation_deg"),
                   "drop_rule": result["rule"]}
        if result["verdict"] == "drop":
            payload.update(status="dropped", reason=result["reason"])
        return ok([payload])

    def measure_cached(self, row: dict, centers, quats, params: UkfThresholdParams, ctx: Context) -> dict:
        """``measure_path``, memoised per (sfm row version, noise model, engine): a new
        threshold or rule limit re-runs the items but not the filter."""
        key = sha256_json({"stage": self.name, "code_version": self.code_version,
                           "input": row.get("data_version"), "noise": asdict(params.noise()),
                           "engine": params.engine})
        path = ctx.workdir / "cache" / self.name / key[:2] / f"{key}.json"
        if path.exists():
            try:
                return json.loads(path.read_text())
            except ValueError:
                pass  # unreadable: measure again
        measured = measure_path(centers, quats, params.noise(), params.engine)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(path, json.dumps(measured).encode(), durable=False)
        return measured
