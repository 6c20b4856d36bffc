"""ukf-threshold: keep the reconstructions whose camera moves like a real camera.

The rules of ``quality.rules`` (too short, static, speed burst, UKF score above the
threshold, translation unobservable) on what ukf-score measured and the parallax numbers
sfm measured (``quality.observability``). Cheap: `pipeline calibrate` changes the
threshold and only this stage re-runs; normalize re-runs only for rows whose verdict
changed. ``translation_observable`` is this stage's verdict with its own limit
(``min_derotated_parallax_deg``); with ``unobservable = "mark"`` an unobservable path
stays ``ok`` with ``translation_observable = false``.
"""
from __future__ import annotations

import pyarrow as pa

from pipeline.stage import Context, Result, Stage, dropped, ok
from quality.observability import MEASURES as OBSERVABILITY_MEASURES
from quality.rules import RuleParams, apply_rules


class UkfThreshold(Stage):
    name = "ukf-threshold"
    upstream = "ukf-score"
    code_version = "5"
    Params = RuleParams
    carry = ("video_id", "title", "video_path", "width", "height", "clip_id", "start_s",
             "duration_s", "preset", "sfm_rung", "registered_fraction", "interpolated_share", "reproj_error",
             "focal_px", "segment_path", "segment_sha256", "segment_frames", "scale", "max_speed_ratio",
             "ukf_score", *OBSERVABILITY_MEASURES)
    columns = {"drop_rule": pa.string(), "translation_observable": pa.bool_()}

    def process(self, row: dict, params: RuleParams, ctx: Context) -> Result:
        verdict = apply_rules({"frames": row["segment_frames"], "static": row["static"],
                               "max_speed_ratio": row["max_speed_ratio"], "score": row["ukf_score"],
                               "worst_frame": row["ukf_worst_frame"],
                               **{c: row.get(c) for c in OBSERVABILITY_MEASURES}}, params)
        payload = {"drop_rule": verdict["rule"], "translation_observable": verdict["translation_observable"]}
        return ok([dropped(payload, verdict["reason"]) if verdict["verdict"] == "drop" else payload])
