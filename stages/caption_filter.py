"""caption-filter: drop clips during which someone speaks.

A clip is dropped when any caption cue that overlaps its time range is dialog (see
``stages.captions``). Non-speech cues and DJI telemetry tracks never drop a clip, and a
video without captions keeps all its clips. A caption file that cannot be parsed is a
``failed`` row naming the file and the cause, for each clip of that video.
"""
from __future__ import annotations

from dataclasses import dataclass

import pyarrow as pa

from pipeline.stage import Context, Result, Stage, drop, fail, ok
from stages.captions import CaptionParseError, CueKind, load_captions, plain_text
from stages.shot_split import ShotSplit


@dataclass
class CaptionFilterParams:
    min_overlap_s: float = 0.0
    """A cue must overlap the clip by more than this to count (0: any overlap)."""


class CaptionFilter(Stage):
    name = "caption-filter"
    upstream = "shot-split"
    code_version = "1"
    Params = CaptionFilterParams
    libraries = ("webvtt-py",)
    columns = {**ShotSplit.columns, "caption_cues": pa.int32(), "caption_kinds": pa.string()}

    def process(self, row: dict, params: CaptionFilterParams, ctx: Context) -> Result:
        clip = {k: row.get(k) for k in ShotSplit.columns}
        path = row.get("captions_path")
        if not path:
            return ok([{**clip, "caption_cues": 0, "caption_kinds": "none"}])
        try:
            cues = load_captions(path, row.get("captions_sha256"))
        except CaptionParseError as exc:
            return fail("CaptionParseError", f"{row['clip_id']}: {exc}")
        start, end = row["start_s"], row["end_s"]
        overlapping = [c for c in cues if min(c.end_s, end) - max(c.start_s, start) > params.min_overlap_s]
        kinds = sorted({c.kind.value for c in overlapping}) or ["none"]
        out = {**clip, "caption_cues": len(overlapping), "caption_kinds": ",".join(kinds)}
        dialog = next((c for c in overlapping if c.kind is CueKind.DIALOG), None)
        if dialog is not None:
            text = plain_text(dialog.text)
            return drop(f"dialog at {dialog.start_s:.2f}-{dialog.end_s:.2f} s: {text[:80]!r}", out)
        return ok([out])
