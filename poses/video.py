"""Video files through PyAV (FFmpeg's libraries; no ffmpeg binary needed).

The one decode helper every layer uses: probe a file, and decode the frames shown at
given times with one seek and one pass (never a full re-decode per frame).
"""
from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from typing import Iterator


class CorruptVideo(Exception):
    """A file that cannot be opened or decoded; the message names it."""


@dataclass
class VideoInfo:
    width: int
    height: int
    fps: float
    duration_s: float
    frames: int | None
    codec: str


def probe_video(path: str) -> VideoInfo:
    """Open the file and decode its first frame; raise ``CorruptVideo`` naming the cause."""
    import av

    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise CorruptVideo(f"{path}: no video stream")
            stream = container.streams.video[0]
            rate = stream.average_rate or stream.guessed_rate or Fraction(0)
            duration = None
            if stream.duration is not None and stream.time_base is not None:
                duration = float(stream.duration * stream.time_base)
            elif container.duration is not None:
                duration = container.duration / av.time_base
            first = next(container.decode(stream), None)
            if first is None:
                raise CorruptVideo(f"{path}: no decodable frame")
            return VideoInfo(width=first.width, height=first.height, fps=float(rate),
                             duration_s=float(duration or 0.0), frames=stream.frames or None,
                             codec=stream.codec_context.name)
    except CorruptVideo:
        raise
    except (av.error.FFmpegError, StopIteration, UnicodeDecodeError) as exc:
        raise CorruptVideo(f"{path}: cannot be decoded ({type(exc).__name__}: {exc})") from None


def iter_frames_at(path: str, times, hold_last: bool = True) -> Iterator[tuple[int, float, object, float]]:
    """``(k, frame_time_s, av.VideoFrame, fps)`` for each of the sorted ``times``: the first
    frame shown within half a frame of ``times[k]``. One seek to the first time, then one
    decode pass. Past the end of the stream the last frame is repeated (``hold_last``) or
    iteration stops. Converting a frame (``frame.to_ndarray``) is left to the caller, so
    frames it does not need cost no conversion."""
    import av

    times = [float(t) for t in times]
    if not times:
        return
    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            tb = float(stream.time_base)
            rate = float(stream.average_rate or 30)
            container.seek(int(times[0] / tb) + (stream.start_time or 0), stream=stream,
                           backward=True, any_frame=False)
            k, last = 0, None
            for frame in container.decode(stream):
                t = float(frame.pts * tb)
                while k < len(times) and t >= times[k] - 0.5 / rate:
                    yield k, t, frame, rate
                    k += 1
                last = (t, frame)
                if k >= len(times):
                    return
            while hold_last and last is not None and k < len(times):
                yield k, last[0], last[1], rate
                k += 1
    except av.error.FFmpegError as exc:
        raise CorruptVideo(f"{path}: cannot be decoded ({exc})") from None


def frames_at(path: str, times) -> list:
    """BGR images (numpy) of the frames shown at ``times``; ``CorruptVideo`` when the
    file ends before the first of them."""
    out = [frame.to_ndarray(format="bgr24") for _, _, frame, _ in iter_frames_at(path, times)]
    if len(out) < len(times):
        raise CorruptVideo(f"{path}: no frame at {float(times[len(out)]):.3f} s")
    return out
