"""Caption files and what their cues are: dialog, non-speech, or drone telemetry.

Parsing is webvtt-py's (WebVTT, and SRT through ``from_srt``). A cue is non-speech when,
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
