"""ukf-threshold: keep the reconstructions whose camera moves like a real camera.

The rules of ``quality.rules`` (too short, static, speed burst, UKF score above the
threshold) on what ukf-score measured. Cheap: `pipeline calibrate` changes the threshold
and only this stage re-runs; normalize re-runs only for rows whose verdict changed.
"""
from __future__ import annotations

import pyarrow as pa

from pipeline.stage import Context, Result, Stage, dropped, ok
from quality.rules import RuleParams, apply_rules


class UkfThreshold(Stage):
    name = "ukf-threshold"
    upstream = "ukf-score"
    code_version = "3"
    Params = RuleParams
    carry = ("video_id", "title", "video_path", "width", "height", "clip_id", "start_s",
             "duration_s", "preset", "registered_fraction", "reproj_error", "focal_px",
             "segment_path", "segment_sha256", "segment_frames", "scale", "max_speed_ratio",
             "ukf_score")
    columns = {"drop_rule": pa.string()}

    def process(self, row: dict, params: RuleParams, ctx: Context) -> Result:
        verdict = apply_rules({"frames": row["segment_frames"], "static": row["static"],
                               "max_speed_ratio": row["max_speed_ratio"], "score": row["ukf_score"],
                               "worst_frame": row["ukf_worst_frame"]}, params)
        payload = {"drop_rule": verdict["rule"]}
        return ok([dropped(payload, verdict["reason"]) if verdict["verdict"] == "drop" else payload])
