"""caption-filter: drop clips during which someone speaks.

A clip is dropped when any caption cue that overlaps its time range is dialog. Non-speech cues and DJI telemetry tracks never drop a clip, and a
video without captions keeps all its clips. A caption file that cannot be parsed is a
``failed`` row naming the file and the cause, for each clip of that video.

What a cue is: dialog, non-speech, or drone telemetry. Parsing is webvtt-py's (WebVTT, and SRT through ``from_srt``). A cue is non-speech when,
once markup is stripped, it holds only bracketed or parenthesised sound descriptions
(``[Music]``, ``(wind)``, ``[Ángeles ríe] [lapicero cae]``), music notes with lyrics
between them (``♪ … ♪``), or nothing at all. A cue is telemetry when it reads like a DJI
on-board SRT record (``FrameCnt``, ``GPS(…)``, ``[iso : …]``, ``BAROMETER`` …). Anything
else is dialog, including ``[Alba] En 1928`` (a speaker tag followed by speech).
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from enum import Enum
from functools import lru_cache
from pathlib import Path

import pyarrow as pa

from pipeline.config import bounded
from pipeline.stage import Context, Result, Stage, drop, fail, ok


class CaptionParseError(Exception):
    pass


class CueKind(str, Enum):
    DIALOG = "dialog"
    NON_SPEECH = "non-speech"
    TELEMETRY = "telemetry"


@dataclass(frozen=True)
class Cue:
    start_s: float
    end_s: float
    text: str
    kind: CueKind


_TAGS = re.compile(r"<[^>]*>|\{\\[^}]*\}")  # <i>, <c.color>, <00:01.000>, <font …>, {\an8}
_BRACKETED = re.compile(r"\[[^\]]*\]|\([^)]*\)|（[^）]*）|【[^】]*】")
_MUSIC = re.compile(r"[♪♫♬♩][^♪♫♬♩]*[♪♫♬♩]|[♪♫♬♩]")
_TELEMETRY_KEYS = re.compile(
    r"FrameCnt|SrtCnt|DiffTime|HOME\(|GPS\(|BAROMETER|\blatitude\b|\blongitude\b|rel_alt|"
    r"abs_alt|\biso\s*:|\bshutter\s*:|\bfnum\s*:|focal_len|\bEV\s*:|\bct\s*:|color_md|"
    r"\bF/\d|\bH\.S\b|\bD\s+\d+(\.\d+)?m", re.IGNORECASE)


def plain_text(text: str) -> str:
    text = _TAGS.sub("", text)
    text = text.replace("&nbsp;", " ").replace("&amp;", "&").replace("&lt;", "<").replace("&gt;", ">")
    return " ".join(text.split())


def classify_cue(text: str) -> CueKind:
    plain = plain_text(text)
    if len(_TELEMETRY_KEYS.findall(plain)) >= 2:
        return CueKind.TELEMETRY
    rest = _MUSIC.sub(" ", _BRACKETED.sub(" ", plain))
    rest = re.sub(r"^[\s\-–—:>]+", "", rest)  # dialog dashes, speaker arrows
    if not re.search(r"\w", rest):
        return CueKind.NON_SPEECH
    return CueKind.DIALOG


def parse_captions(path: str | Path) -> list[Cue]:
    """All cues of a WebVTT or SRT file; ``CaptionParseError`` names the file and cause."""
    import webvtt
    from webvtt.errors import MalformedFileError

    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise CaptionParseError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if not raw.strip():
        raise CaptionParseError(f"{path}: caption file is empty ({len(raw)} bytes)")
    head = raw.lstrip(b"\xef\xbb\xbf").lstrip()[:6]
    try:
        captions = webvtt.read(str(path)) if head == b"WEBVTT" else webvtt.from_srt(str(path))
    except (MalformedFileError, UnicodeDecodeError, ValueError) as exc:
        raise CaptionParseError(f"{path}: not a valid {'WebVTT' if head == b'WEBVTT' else 'SRT'} "
                                f"file ({type(exc).__name__}: {exc})") from None
    # Cue.start_in_seconds is truncated to whole seconds in webvtt-py 0.6; parse the text.
    cues = [Cue(_seconds(c.start), _seconds(c.end), c.raw_text, classify_cue(c.raw_text))
            for c in captions]
    if not cues:
        _check_no_stray_text(path, raw)
    _check_cue_times(path, raw, cues, [c.identifier for c in captions])
    _check_complete(path, cues)
    return cues


def _seconds(timestamp: str) -> float:
    total = 0.0
    for part in timestamp.replace(",", ".").split(":"):
        total = total * 60 + float(part)
    return total


_HEADER_LINE = re.compile(r"^(WEBVTT|NOTE|STYLE|REGION|Kind:|Language:|::cue|\}|##)")


def _check_no_stray_text(path: Path, raw: bytes) -> None:
    """No cues is fine for a header-only file; not when text was there and nothing parsed."""
    lines = raw.decode("utf-8", "replace").splitlines()
    stray = [ln for ln in lines if ln.strip() and not _HEADER_LINE.match(ln.strip())]
    if stray:
        raise CaptionParseError(f"{path}: no caption cue could be parsed from {len(stray)} line(s) "
                                f"of text, first: {stray[0][:60]!r}")


_TIMESTAMP = r"(?:\d+:)?\d{1,2}:\d{1,2}[.,]\d+"
_TIMING = re.compile(rf"^\s*{_TIMESTAMP}\s*-->\s*{_TIMESTAMP}")
_TIMING_LIKE = re.compile(r"^\s*-?[\d:.,\s]+-->")  # what a cue timing line starts as


def _check_cue_times(path: Path, raw: bytes, cues: list[Cue], identifiers: list[str | None]) -> None:
    """Every cue's times must be readable, non-negative and in order. A cue that ends before
    it starts overlaps no clip, and webvtt-py skips a cue with a negative time without a
    word; either way its speech would never drop a clip, so the file fails instead."""
    lines = raw.decode("utf-8", "replace").splitlines()
    # WebVTT forbids "-->" outside timing lines; SRT text may hold one, but not at the
    # start of a line after nothing but digits and separators.
    arrows = [(n, line.strip()) for n, line in enumerate(lines, 1) if _TIMING_LIKE.match(line)]
    if len(arrows) > len(cues):
        for n, line in arrows:
            if not _TIMING.match(line):
                problem = "a negative time" if re.search(r"(?:^|\s)-\s*\d", line) else "an unreadable time"
                raise CaptionParseError(f"{path}: the cue at line {n} has {problem} ({line[:60]!r}), "
                                        f"so it was not read")
    bad = next(((i, c) for i, c in enumerate(cues) if c.start_s < 0 or c.end_s < c.start_s), None)
    if bad is None:
        return
    index, cue = bad
    # webvtt-py keeps no line numbers: the n-th timing line is the n-th cue's when every
    # timing line became a cue; when that cannot be told the line is left out.
    where = f"cue {index + 1}"
    if identifiers[index]:
        where += f" ({identifiers[index]!r})"
    if len(arrows) == len(cues):
        where += f" at line {arrows[index][0]}"
    problem = "starts before 0" if cue.start_s < 0 else "ends before it starts"
    raise CaptionParseError(f"{path}: {where} {problem} ({cue.start_s:.3f} --> {cue.end_s:.3f} s): "
                            f"{plain_text(cue.text)[:60]!r}")


def _check_complete(path: Path, cues: list[Cue]) -> None:
    """A telemetry track whose last record has fewer fields than the others was cut off
    mid-write (a truncated download or an SD card pulled early)."""
    if len(cues) < 3 or cues[0].kind is not CueKind.TELEMETRY:
        return
    fields = [len(_TELEMETRY_KEYS.findall(plain_text(c.text))) for c in cues]
    typical = sorted(fields)[len(fields) // 2]
    if fields[-1] < typical:
        last = cues[-1]
        raise CaptionParseError(
            f"{path}: caption file is truncated: its last cue ({last.start_s:.3f}-{last.end_s:.3f} s) "
            f"has {fields[-1]} of the {typical} telemetry fields every other cue has")


@lru_cache(maxsize=64)
def _cached(path: str, sha256: str | None) -> tuple[Cue, ...]:
    return tuple(parse_captions(path))


def load_captions(path: str, sha256: str | None = None) -> tuple[Cue, ...]:
    """Parsed once per worker process for all the clips of one video."""
    return _cached(path, sha256)

@dataclass
class CaptionFilterParams:
    min_overlap_s: float = bounded(0.0, ge=0)
    """A cue must overlap the clip by more than this to count (0: any overlap)."""


class CaptionFilter(Stage):
    name = "caption-filter"
    upstream = "shot-split"
    code_version = "2"
    Params = CaptionFilterParams
    libraries = ("webvtt-py",)
    carry = ("video_id", "title", "video_path", "video_sha256", "width", "height", "clip_id",
             "start_s", "end_s", "duration_s", "fps")
    columns = {"caption_cues": pa.int32(), "caption_kinds": pa.string()}

    def process(self, row: dict, params: CaptionFilterParams, ctx: Context) -> Result:
        path = row.get("captions_path")
        if not path:
            return ok([{"caption_cues": 0, "caption_kinds": "none"}])
        try:
            cues = load_captions(path, row.get("captions_sha256"))
        except CaptionParseError as exc:
            return fail("CaptionParseError", f"{row['clip_id']}: {exc}")
        start, end = row["start_s"], row["end_s"]
        overlapping = [c for c in cues if min(c.end_s, end) - max(c.start_s, start) > params.min_overlap_s]
        kinds = sorted({c.kind.value for c in overlapping}) or ["none"]
        out = {"caption_cues": len(overlapping), "caption_kinds": ",".join(kinds)}
        dialog = next((c for c in overlapping if c.kind is CueKind.DIALOG), None)
        if dialog is not None:
            text = plain_text(dialog.text)
            return drop(f"dialog at {dialog.start_s:.2f}-{dialog.end_s:.2f} s: {text[:80]!r}", out)
        return ok([out])
