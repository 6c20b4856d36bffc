"""The measurements the quality rules look at, and the rules themselves.

``measure_path`` is the expensive half (the UKF and RTS smoother) and depends only on the
noise model; ``apply_rules`` is the cheap half and depends only on the limits. The
pipeline runs them as two stages (ukf-score, ukf-threshold), so a new threshold re-runs
the rules alone.

Rules, in order (the paper's §"Reconstruction filtering"); the first that fails is the
drop reason:

1. ``too short``: fewer than ``min_frames`` (15) frames in the longest gap-free run.
2. ``static``: no camera motion to normalise by.
3. ``speed burst``: after scaling so the mean per-frame camera speed is 1, the largest
   speed exceeds ``max_speed_ratio`` (3) × the mean.
4. ``ukf score``: the UKF/RTS-smoothed path is more than ``threshold`` (0.2 normalised
   units, a fifth of the mean per-frame displacement) away from an original camera
   centre at some frame.
5. ``unobservable``: the reconstruction had too little parallax to fix the camera's
   translation (``quality.observability``: pans, hovers). ``unobservable = "drop"``
   drops the path; ``"mark"`` keeps it with ``translation_observable = False`` (its
   rotations are sound; training should mask its translation loss). A path without the
   observability numbers (a model made before they existed) is not judged
   (``translation_observable`` None).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from pipeline.config import bounded, execution_only
from poses.path import speeds
from quality.observability import MIN_DEROTATED_PARALLAX_DEG, observable_verdict, verdict_reason
from quality.ukf import NoiseModel, score_path

DEFAULT_NOISE = NoiseModel()


@dataclass
class ScoreParams:
    position_noise: float = bounded(DEFAULT_NOISE.position, gt=0)
    """UKF measurement noise of a camera centre (normalised units)."""
    rotation_noise: float = bounded(DEFAULT_NOISE.rotation, gt=0)
    """UKF measurement noise of each quaternion component."""
    acceleration_noise: float = bounded(DEFAULT_NOISE.acceleration, gt=0)
    """UKF process noise: change of velocity per frame (normalised units). Chosen on the
    EuRoC / UZH-FPV windows (tests/test_ukf.py): all clean windows score ≤ 0.15."""
    angular_acceleration_noise: float = bounded(DEFAULT_NOISE.angular_acceleration, gt=0)
    """UKF process noise: change of angular velocity per frame (radians)."""
    engine: Literal["fast", "filterpy"] = execution_only("fast")
    """``fast`` (filterpy's UKF equations on whole sigma-point arrays) or ``filterpy`` (its
    per-point loop, ~25× slower, the same numbers to 1e-13)."""

    def noise(self) -> NoiseModel:
        return NoiseModel(self.position_noise, self.rotation_noise, self.acceleration_noise,
                          self.angular_acceleration_noise)


@dataclass
class RuleParams:
    threshold: float = bounded(0.2, gt=0)
    """Drop a path whose largest distance from its UKF-smoothed path exceeds this (in mean
    per-frame displacements). Set by `pipeline calibrate` from labeled reconstructions."""
    min_frames: int = bounded(15, ge=3)
    """Shortest accepted run of consecutive registered frames (15 = 1 s at 15 fps)."""
    max_speed_ratio: float = bounded(3.0, gt=1)
    """Drop a path whose fastest frame-to-frame speed exceeds this multiple of its mean."""
    unobservable: Literal["drop", "mark"] = "drop"
    """A path whose translation SfM could not observe (too little parallax: pans, hovers):
    ``drop`` it, or ``mark`` it (kept, ``translation_observable = false``: rotations are
    sound, positions are not; for a trainer that masks the translation loss)."""
    min_derotated_parallax_deg: float = bounded(MIN_DEROTATED_PARALLAX_DEG, ge=0, le=180)
    """Translation is observable only if the 90th percentile of the points' parallax left
    once the rotation between frames is removed reaches this (degrees; calibrated on
    rendered pans, orbits, hovers and forward flights: bench/observability.py)."""


MEASUREMENTS = ("frames", "static", "scale", "mean_speed", "max_speed_ratio", "score",
                "worst_frame", "mean_distance", "rotation_deviation_deg")


def measure_path(centers: np.ndarray, quats: np.ndarray, params: ScoreParams) -> dict:
    """Speeds and UKF score of one gap-free path on an exact frame grid."""
    centers = np.asarray(centers, float)
    out = dict.fromkeys(MEASUREMENTS)
    out.update(frames=len(centers), static=False)
    if len(centers) < 3:
        return out
    if not (np.isfinite(centers).all() and np.isfinite(quats).all()):
        bad = int(np.flatnonzero(~np.isfinite(np.c_[centers, quats]).all(1))[0])
        raise ValueError(f"NaN or infinite value in pose {bad}")
    step = speeds(centers)
    mean = float(step.mean())
    if mean <= 1e-12 * max(1.0, float(np.abs(centers).max())):
        out["static"] = True
        return out
    scored = score_path((centers - centers[0]) / mean, quats, params.noise(), params.engine)
    out.update(scale=1.0 / mean, mean_speed=mean, max_speed_ratio=float(step.max() / mean),
               score=scored["score"], worst_frame=scored["worst_frame"],
               mean_distance=scored["mean_distance"],
               rotation_deviation_deg=scored["rotation_deviation_deg"])
    return out


def apply_rules(measured: dict, params: RuleParams) -> dict:
    """The verdict (``keep`` / ``drop``) and, for a drop, the first rule that fails."""
    limit = params.min_derotated_parallax_deg
    observable = observable_verdict(measured, limit)  # None: not measured
    out = {**measured, "verdict": "keep", "rule": None, "reason": None, "translation_observable": observable}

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
    if observable is False and params.unobservable == "drop":
        return dropped("unobservable", verdict_reason(measured, limit))
    return out


def evaluate_path(centers: np.ndarray, quats: np.ndarray, score: ScoreParams | None = None,
                  rules: RuleParams | None = None) -> dict:
    """Measurements and verdict of one gap-free path on an exact frame grid."""
    return apply_rules(measure_path(centers, quats, score or ScoreParams()), rules or RuleParams())
