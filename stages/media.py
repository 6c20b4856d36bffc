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
