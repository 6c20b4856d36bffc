"""shot-split: one video → its shots (PySceneDetect), as clips of 1–10 s.

Cuts come from PySceneDetect's ``ContentDetector`` fed by our own decode loop: PyAV with
frame threading, then the same downscale as ``scenedetect``'s auto-downscale
(``cv2.resize``, linear) so the detector sees what the CLI feeds it and finds the same cuts.
Times are presentation timestamps in seconds, so variable-frame-rate video is handled;
frame numbers are indices of decoded frames. Shots shorter than ``min_clip_s`` become
dropped rows; longer than ``max_clip_s`` are split into equal parts of at most that length.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction

import numpy as np
import pyarrow as pa

from pipeline.config import bounded, execution_only
from pipeline.stage import Context, Result, Stage, dropped, fail, ok
from poses.video import CorruptVideo


@dataclass
class ShotSplitParams:
    threshold: float = bounded(27.0, gt=0)
    """ContentDetector threshold on the weighted HSV frame difference (PySceneDetect default)."""
    min_scene_len: int = bounded(15, ge=1)
    """Frames a shot must last before another cut is accepted (PySceneDetect default)."""
    min_clip_s: float = bounded(1.0, ge=0)
    """Shots shorter than this are dropped (the paper: < 1 s)."""
    max_clip_s: float = bounded(10.0, gt=0)
    """Shots longer than this are split into equal parts no longer than this (paper: 10 s)."""
    decode_threads: int = execution_only(0)
    """Decoder threads per video (0: FFmpeg's choice)."""


@dataclass
class Shots:
    cuts_s: list[float]
    """Start time of every shot after the first."""
    pts_s: np.ndarray
    """Presentation time of every decoded frame."""
    end_s: float
    fps: float


def detect_shots(path: str, threshold: float = 27.0, min_scene_len: int = 15,
                 decode_threads: int = 0) -> Shots:
    import av

    try:
        return _detect_shots(path, threshold, min_scene_len, decode_threads)
    except av.error.FFmpegError as exc:
        raise CorruptVideo(f"{path}: cannot be decoded ({type(exc).__name__}: {exc})") from None


def _detect_shots(path: str, threshold: float, min_scene_len: int, decode_threads: int) -> Shots:
    import av
    import cv2
    from scenedetect.common import FrameTimecode, Timecode
    from scenedetect.detectors import ContentDetector
    from scenedetect.scene_manager import compute_downscale_factor

    cuts: list[float] = []
    times: list[float] = []
    with av.open(path) as container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        if decode_threads:
            stream.thread_count = decode_threads
        rate = Fraction(stream.average_rate or stream.guessed_rate or 30)
        time_base = Fraction(stream.time_base)
        width, height = stream.codec_context.width, stream.codec_context.height
        factor = compute_downscale_factor(width)
        size = (max(1, round(width / factor)), max(1, round(height / factor)))
        detector = ContentDetector(threshold=threshold, min_scene_len=min_scene_len)
        last_duration = float(1 / rate)
        timecode = None
        for frame in container.decode(stream):
            if frame.pts is None:
                continue
            image = frame.to_ndarray(format="bgr24")
            if factor > 1:
                image = cv2.resize(image, size, interpolation=cv2.INTER_LINEAR)
            timecode = FrameTimecode(Timecode(pts=frame.pts, time_base=time_base), fps=rate)
            for cut in detector.process_frame(timecode, image):
                cuts.append(float(cut.seconds))
            if times:
                last_duration = float(frame.pts * time_base) - times[-1]
            times.append(float(frame.pts * time_base))
        if timecode is not None:
            cuts.extend(float(c.seconds) for c in detector.post_process(timecode))
    if not times:
        raise CorruptVideo(f"{path}: no decodable frames")
    pts = np.asarray(times)
    return Shots(cuts_s=cuts, pts_s=pts, end_s=float(pts[-1] + max(last_duration, 0.0)),
                 fps=float(rate))


def clip_bounds(shots: Shots, min_clip_s: float, max_clip_s: float):
    """Yield (scene_index, part_index, start_frame, end_frame, start_s, end_s, keep).

    A shot of at most ``max_clip_s`` is one clip: a 10-s shot is the model's whole context
    and the paper splits only longer ones. A longer shot is cut into
    ``ceil(duration / max_clip_s)`` near-equal parts, more if snapping the cuts to frames
    would leave a part over ``max_clip_s``.
    """
    pts = shots.pts_s
    starts = [0] + [int(np.searchsorted(pts, c - 1e-6)) for c in shots.cuts_s]
    bounds = sorted(set(starts)) + [len(pts)]
    time_at = lambda i: float(pts[i]) if i < len(pts) else shots.end_s  # noqa: E731
    # Durations are differences of timestamps rounded to the stream's time base (1 ms in
    # Matroska/WebM), and a shot ending the video ends at an end time extrapolated from
    # the last frame interval, so an exactly max_clip_s shot can measure a tick longer.
    # A tenth of a frame absorbs that and is far below any real extra frame.
    tol = 0.1 / shots.fps
    for scene, (a, b) in enumerate(zip(bounds, bounds[1:])):
        start_s, end_s = time_at(a), time_at(b)
        duration = end_s - start_s
        if duration < min_clip_s:
            yield scene, 0, a, b, start_s, end_s, False
            continue
        parts = max(1, math.ceil((duration - tol) / max_clip_s))
        while True:
            edges = [a] + [int(np.searchsorted(pts, start_s + k * duration / parts - 1e-6))
                           for k in range(1, parts)] + [b]
            longest = max(time_at(q) - time_at(p) for p, q in zip(edges, edges[1:]))
            # A cut snaps forward to the next frame, so a part can run up to a frame past
            # duration / parts; one more part brings it back under max_clip_s.
            if longest <= max_clip_s + tol or parts >= b - a:
                break
            parts += 1
        for part, (pa_, pb) in enumerate(zip(edges, edges[1:])):
            yield scene, part, pa_, pb, time_at(pa_), time_at(pb), True


class ShotSplit(Stage):
    name = "shot-split"
    upstream = "scrape"
    code_version = "3"
    Params = ShotSplitParams
    libraries = ("scenedetect-headless", "av", "opencv-python-headless")
    carry = ("video_id", "title", "video_path", "video_sha256", "captions_path", "captions_sha256",
             "captions_kind", "width", "height")
    columns = {
        "clip_id": pa.string(), "scene_index": pa.int32(), "part_index": pa.int32(),
        "start_s": pa.float64(), "end_s": pa.float64(), "duration_s": pa.float64(),
        "start_frame": pa.int64(), "end_frame": pa.int64(), "fps": pa.float64(),
    }

    def process(self, row: dict, params: ShotSplitParams, ctx: Context) -> Result:
        path = row["video_path"]
        try:
            shots = detect_shots(path, params.threshold, params.min_scene_len, params.decode_threads)
        except CorruptVideo as exc:
            return fail("CorruptVideo", f"{row['video_id']}: {exc}")
        rows = []
        for scene, part, a, b, start_s, end_s, keep in clip_bounds(shots, params.min_clip_s, params.max_clip_s):
            clip = {"clip_id": f"{row['video_id']}/s{scene:04d}p{part:02d}",
                    "scene_index": scene, "part_index": part, "start_s": round(start_s, 6),
                    "end_s": round(end_s, 6), "duration_s": round(end_s - start_s, 6),
                    "start_frame": a, "end_frame": b, "fps": round(shots.fps, 6)}
            rows.append(clip if keep else dropped(
                clip, f"shorter than {params.min_clip_s:g} s ({end_s - start_s:.2f} s)"))
        return ok(rows)
