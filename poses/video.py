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


def scaled_size(width: int, height: int, max_height: int | None) -> tuple[int, int]:
    """``(width, height)`` shrunk to at most ``max_height`` rows, aspect kept, both even
    (what swscale and the encoders like); never enlarged."""
    if not max_height or height <= max_height:
        return width, height
    scale = max_height / height
    return max(2, 2 * round(width * scale / 2)), max(2, 2 * round(max_height / 2))


def frame_to_array(frame, max_height: int | None = None, format: str = "bgr24"):
    """A decoded ``av.VideoFrame`` as a numpy image of at most ``max_height`` rows: one
    swscale call scales and converts the decoder's YUV planes together (area averaging,
    like ``cv2.INTER_AREA``), so a 1080p frame is never expanded to full-size RGB first."""
    width, height = scaled_size(frame.width, frame.height, max_height)
    if (width, height) == (frame.width, frame.height):
        return frame.to_ndarray(format=format)
    return frame.to_ndarray(width=width, height=height, format=format, interpolation="AREA")


def _tick_windows(times: list[float], rate: float):
    """``wanted(t)``: whether a frame shown at ``t`` can be the one ``iter_frames_at``
    yields for some tick (within half a frame of it)."""
    import bisect

    half = 0.5 / rate + 1e-6

    def wanted(t: float) -> bool:
        i = bisect.bisect_left(times, t - half)
        return i < len(times) and times[i] <= t + half

    return wanted


def iter_frames_at(path: str, times, hold_last: bool = True,
                   skip_unneeded: bool = False) -> Iterator[tuple[int, float, object, float]]:
    """``(k, frame_time_s, av.VideoFrame, fps)`` for each of the sorted ``times``: the first
    frame shown within half a frame of ``times[k]``. One seek to the first time, then one
    decode pass. Past the end of the stream the last frame is repeated (``hold_last``) or
    iteration stops. Converting a frame (``frame_to_array``) is left to the caller, so
    frames it does not need cost no conversion.

    ``skip_unneeded``: packets whose frame is more than half a frame from every tick are
    decoded with FFmpeg's ``skip_frame = NONREF``: a frame no other frame refers to (most
    B-frames) is then not decoded at all, while reference frames still are (the frames
    after them need them). On a constant-rate video the frames yielded are exactly those
    of the full decode; sampling 30 fps at 15 fps skips about a quarter of the decoding."""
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
            wanted = _tick_windows(times, rate)
            codec = stream.codec_context
            container.seek(int(times[0] / tb) + (stream.start_time or 0), stream=stream,
                           backward=True, any_frame=False)
            k, last = 0, None
            for packet in container.demux(stream):
                if skip_unneeded:
                    # read by the decoder when it takes this packet (frame threads copy it)
                    needed = packet.pts is None or wanted(float(packet.pts * tb))
                    codec.skip_frame = "DEFAULT" if needed else "NONREF"
                for frame in packet.decode():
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


def frames_at(path: str, times, max_height: int | None = None) -> list:
    """BGR images (numpy, at most ``max_height`` rows) of the frames shown at ``times``;
    ``CorruptVideo`` when the file ends before the first of them."""
    out = [frame_to_array(frame, max_height) for _, _, frame, _ in iter_frames_at(path, times)]
    if len(out) < len(times):
        raise CorruptVideo(f"{path}: no frame at {float(times[len(out)]):.3f} s")
    return out
