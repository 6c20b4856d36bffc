"""Probing video files with PyAV (FFmpeg's libraries, no ffmpeg binary needed)."""
from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction

import av


class CorruptVideo(Exception):
    pass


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


def frames_at(path: str, times: list[float]) -> list:
    """BGR images of the frames shown at ``times`` (sorted, seconds): one seek to the
    first, then one decode pass; each time takes the first frame within half a frame."""
    import numpy as np  # noqa: F401  (to_ndarray needs it)

    out = []
    if not times:
        return out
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
                    out.append(frame.to_ndarray(format="bgr24"))
                    k += 1
                last = frame
                if k >= len(times):
                    break
            while k < len(times) and last is not None:  # past the end: hold the last frame
                out.append(last.to_ndarray(format="bgr24"))
                k += 1
    except av.error.FFmpegError as exc:
        raise CorruptVideo(f"{path}: cannot be decoded ({exc})") from None
    if len(out) < len(times):
        raise CorruptVideo(f"{path}: no frame at {times[len(out)]:.3f} s")
    return out
