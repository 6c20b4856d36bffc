"""scrape: sources → downloaded landscape videos with English captions (yt-dlp).

A source is a URL (a video page, playlist or channel), a search (``ytsearchN:query``, or
plain text, searched as ``ytsearch{search_results}:text``) or a local video file. One source
is one item; it yields one row per video found. Videos whose title, description or tags hit
the blacklist, and portrait videos (w/h ≤ 1), are dropped with the reason. Rate limits and
bot checks are transient (retried with backoff); unavailable or private videos are
permanent ``failed`` rows. Downloads resume from their ``.part`` file after a kill.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import unicodedata
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa

from manifests.hashing import sha256_file
from pipeline.sources import looks_local
from pipeline.config import bounded, execution_only
from pipeline.stage import Context, Result, Row, Stage, drop, dropped, fail, failed, ok
from poses.video import CorruptVideo, probe_video

BLACKLIST = ["weapon", "soldier", "attack", "strike", "military", "surveillance", "horror",
             "war", "army", "combat", "missile", "bomb", "gun", "kamikaze", "explosive"]

TRANSIENT_PATTERNS = [r"HTTP Error 429", r"Too Many Requests", r"confirm you.re not a bot",
                      r"Sign in to confirm", r"timed out", r"Connection reset",
                      r"Temporary failure in name resolution", r"HTTP Error 5\d\d",
                      r"IncompleteRead", r"Remote end closed connection"]
UNAVAILABLE_PATTERNS = [r"HTTP Error 404", r"HTTP Error 410", r"HTTP Error 403",
                        r"Video unavailable", r"[Pp]rivate video", r"has been removed",
                        r"not available", r"Unsupported URL", r"does not exist"]

CAPTION_SUFFIXES = (".en.vtt", ".vtt", ".en.srt", ".srt", ".SRT")


@dataclass
class ScrapeParams:
    max_height: int = bounded(1080, ge=144)
    """Highest video resolution downloaded (the paper uses 1080p)."""
    search_results: int = bounded(20, ge=1)
    """Results fetched for a plain-text query (searched on YouTube)."""
    blacklist: list[str] = field(default_factory=lambda: list(BLACKLIST))
    """Whole words (plural forms too) that drop a video when found in its title,
    description or tags."""
    caption_langs: list[str] = field(default_factory=lambda: ["en", "en-orig", "en-US", "en-GB"])
    """Caption languages fetched, uploaded and auto-generated alike, first found wins."""
    sleep_interval_s: float = execution_only(0.0)
    """Minimum sleep before each download (yt-dlp ``--sleep-interval``); raise it for YouTube."""
    max_sleep_interval_s: float = execution_only(0.0)
    """Upper bound of the random sleep before each download (``--max-sleep-interval``)."""
    sleep_requests_s: float = execution_only(0.0)
    """Sleep between metadata requests (``--sleep-requests``)."""
    rate_limit: str | None = execution_only(None)
    """Download speed cap, e.g. ``"4M"`` (``--limit-rate``)."""
    socket_timeout_s: float = execution_only(30.0)
    """Network timeout of one request; a timeout is a transient failure."""


def blacklist_hit(words: list[str], *texts: str) -> str | None:
    if not words:
        return None
    pattern = re.compile(r"\b(" + "|".join(map(re.escape, words)) + r")(s|es)?\b", re.IGNORECASE)
    for text in texts:
        if text and (match := pattern.search(text)):
            return match.group(1).lower()
    return None


def classify_download_error(message: str) -> tuple[str, bool]:
    if any(re.search(p, message) for p in TRANSIENT_PATTERNS):
        return "TransientDownloadError", True
    if any(re.search(p, message) for p in UNAVAILABLE_PATTERNS):
        return "Unavailable", False
    return "DownloadError", False


def safe_id(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("._")[:120] or "video"


def local_video_id(path: Path) -> str:
    """``local-<slug>-<10 hex>`` for a local video file.

    The stem alone is not unique (``x/clip.mp4`` and ``y/clip.mp4``; ``café`` and ``cafè``
    once accents are stripped), and clip ids, stats and anything keyed by ``video_id`` would
    merge such videos. The hash is of the resolved absolute path, so the id is the same on
    every run and for every spelling of the same file, and differs between files. The slug is
    only for people reading ids: accents are transliterated (NFKD, combining marks dropped)
    rather than deleted, and it is cut so the whole id stays within ``safe_id``'s 120 chars.
    """
    resolved = path.resolve()
    digest = hashlib.sha256(os.fsencode(resolved)).hexdigest()[:10]
    ascii_stem = unicodedata.normalize("NFKD", path.stem).encode("ascii", "ignore").decode()
    slug = safe_id(ascii_stem)[:100]
    return f"local-{slug}-{digest}"


class _Collect:
    """yt-dlp logger that keeps errors for the row instead of printing them."""

    def __init__(self):
        self.errors: list[str] = []

    def debug(self, msg):
        pass

    info = warning = debug

    def error(self, msg):
        self.errors.append(re.sub(r"\x1b\[[0-9;]*m", "", str(msg)))


class Scrape(Stage):
    name = "scrape"
    upstream = None
    code_version = "2"
    Params = ScrapeParams
    unversioned = frozenset({"video_path", "captions_path", "info_path"})
    columns = {
        "source": pa.string(), "video_id": pa.string(), "url": pa.string(),
        "extractor": pa.string(), "title": pa.string(), "description": pa.string(),
        "tags": pa.string(), "uploader": pa.string(), "duration_s": pa.float64(),
        "width": pa.int32(), "height": pa.int32(), "fps": pa.float64(), "codec": pa.string(),
        "video_path": pa.string(), "video_sha256": pa.string(), "video_bytes": pa.int64(),
        "captions_path": pa.string(), "captions_lang": pa.string(), "captions_kind": pa.string(),
        "captions_sha256": pa.string(), "info_path": pa.string(),
    }

    def process(self, row: dict, params: ScrapeParams, ctx: Context) -> Result:
        source = row["source"]
        path = Path(source)
        if looks_local(source) or path.exists():
            return self._local(source, path, params)
        return self._remote(source, params, ctx)

    # -- local files ---------------------------------------------------------------------
    def _local(self, source: str, path: Path, params: ScrapeParams) -> Result:
        if not path.is_file():
            return fail("FileNotFoundError", f"{source}: no such file or folder")
        captions = next((path.with_name(path.stem + s) for s in CAPTION_SUFFIXES
                         if path.with_name(path.stem + s).is_file()), None)
        meta = {"source": source, "video_id": local_video_id(path), "url": None,
                "extractor": "local", "title": path.stem, "description": None, "tags": "[]",
                "uploader": None, "info_path": None}
        return self._finish(meta, path, captions, "sidecar" if captions else None, "en", params)

    # -- yt-dlp --------------------------------------------------------------------------
    def _ydl_options(self, params: ScrapeParams, ctx: Context, logger: _Collect) -> dict:
        h = params.max_height
        # downloads are shared by identity (extractor + video id): yt-dlp resumes .part files
        media = ctx.shared_dir(self.name)
        options = {
            # Video-only or progressive mp4: no merging, hence no ffmpeg binary needed.
            "format": (f"bv*[height<=?{h}][ext=mp4][vcodec^=avc1]/bv*[height<=?{h}][ext=mp4]/"
                       f"b[height<=?{h}][ext=mp4]/bv*[height<=?{h}]/b[height<=?{h}]"),
            "outtmpl": str(media / "%(extractor_key)s-%(id)s" / "video.%(ext)s"),
            "restrictfilenames": True, "windowsfilenames": True,
            "writesubtitles": True, "writeautomaticsub": True,
            "subtitleslangs": params.caption_langs, "subtitlesformat": "vtt/srt/best",
            "writeinfojson": True, "continuedl": True, "noprogress": True,
            "quiet": True, "no_warnings": True, "logger": logger,
            "socket_timeout": params.socket_timeout_s, "retries": 2, "fragment_retries": 2,
            "extract_flat": "in_playlist", "noplaylist": False,
            "sleep_interval": params.sleep_interval_s or None,
            "max_sleep_interval": params.max_sleep_interval_s or None,
            "sleep_interval_requests": params.sleep_requests_s or None,
            "ratelimit": _parse_rate(params.rate_limit),
        }
        return {k: v for k, v in options.items() if v is not None}

    def _remote(self, source: str, params: ScrapeParams, ctx: Context) -> Result:
        import yt_dlp

        query = source
        if not re.match(r"^[a-z][a-z0-9+.-]*:", source):  # plain text: a YouTube search
            query = f"ytsearch{params.search_results}:{source}"
        logger = _Collect()
        with yt_dlp.YoutubeDL(self._ydl_options(params, ctx, logger)) as ydl:
            try:
                info = ydl.extract_info(query, download=False)
            except yt_dlp.utils.DownloadError as exc:
                message = logger.errors[-1] if logger.errors else str(exc)
                error_class, transient = classify_download_error(message)
                return fail(error_class, f"{source}: {message}", transient)
            entries = list(info.get("entries") or []) if info.get("_type") in ("playlist", "multi_video") else [info]
            if not entries:
                return drop(f"{source}: no videos found", {"source": source})
            rows, transient_errors = [], []
            for entry in entries:
                row, transient = self._video(ydl, entry, source, params, logger)
                if transient:
                    transient_errors.append(row)
                rows.append(row)
        if transient_errors and len(transient_errors) == len(rows):
            first = transient_errors[0]
            return fail(first.error_class, first.error_message, transient=True)
        return ok(rows)

    def _video(self, ydl, entry: dict, source: str, params: ScrapeParams,
               logger: _Collect) -> tuple[Row, bool]:
        """One entry of a search or playlist → its row, and whether its failure is transient."""
        import yt_dlp

        url = entry.get("webpage_url") or entry.get("url")
        base = {"source": source, "url": url, "video_id": safe_id(
            f"{entry.get('ie_key') or entry.get('extractor_key') or 'video'}-{entry.get('id')}")}
        try:
            if entry.get("_type") == "url":  # flat search/playlist entry: resolve it
                entry = ydl.extract_info(url, download=False, process=False)
            meta = self._meta(entry, source)
            hit = blacklist_hit(params.blacklist, meta["title"], meta["description"] or "",
                                " ".join(json.loads(meta["tags"])))
            if hit:
                return dropped({**base, **meta}, f"blacklisted word: {hit}"), False
            w, h = entry.get("width"), entry.get("height")
            if w and h and w / h <= 1:
                return dropped({**base, **meta}, f"portrait video ({w}x{h})"), False
            info = ydl.process_ie_result(entry, download=True)
        except yt_dlp.utils.DownloadError as exc:
            message = logger.errors[-1] if logger.errors else str(exc)
            error_class, transient = classify_download_error(message)
            return failed(base, error_class, f"{url}: {message}"), transient
        downloads = info.get("requested_downloads") or [{}]
        video_path = downloads[0].get("filepath") or info.get("filepath")
        if not video_path or not Path(video_path).is_file():
            return failed({**base, **meta}, "DownloadError", f"{url}: yt-dlp reported no downloaded file"), False
        captions, lang, kind = None, None, None
        requested = info.get("requested_subtitles") or {}
        for want in params.caption_langs:
            if want in requested and requested[want].get("filepath") and Path(requested[want]["filepath"]).is_file():
                captions, lang = Path(requested[want]["filepath"]), want
                kind = "uploaded" if want in (info.get("subtitles") or {}) else "auto"
                break
        meta["info_path"] = str(Path(video_path).with_name("video.info.json"))
        result = self._finish(meta, Path(video_path), captions, kind, lang, params)
        if result.failed:
            return failed({**base, **meta}, result.error_class, f"{url}: {result.error_message}"), False
        row = result.rows[0]
        return Row({**base, **row.payload}, row.status, row.reason), False

    @staticmethod
    def _meta(entry: dict, source: str) -> dict:
        return {"extractor": entry.get("extractor_key") or entry.get("ie_key"),
                "title": entry.get("title"), "description": entry.get("description"),
                "tags": json.dumps(entry.get("tags") or []), "uploader": entry.get("uploader"),
                "info_path": None}

    # -- common --------------------------------------------------------------------------
    def _finish(self, meta: dict, video: Path, captions: Path | None, kind: str | None,
                lang: str | None, params: ScrapeParams) -> Result:
        try:
            probe = probe_video(str(video))
        except CorruptVideo as exc:
            return fail("CorruptVideo", str(exc))
        row = {**meta, "duration_s": probe.duration_s, "width": probe.width,
               "height": probe.height, "fps": probe.fps, "codec": probe.codec,
               "video_path": str(video.resolve()), "video_sha256": sha256_file(video),
               "video_bytes": video.stat().st_size,
               "captions_path": str(captions.resolve()) if captions else None,
               "captions_lang": lang if captions else None, "captions_kind": kind,
               "captions_sha256": sha256_file(captions) if captions else None}
        if probe.width / probe.height <= 1:
            return ok([dropped(row, f"portrait video ({probe.width}x{probe.height})")])
        return ok([row])


def _parse_rate(text: str | None) -> int | None:
    if not text:
        return None
    match = re.fullmatch(r"(\d+(?:\.\d+)?)([KMG]?)", text.strip(), re.IGNORECASE)
    if not match:
        raise ValueError(f"rate_limit {text!r}: expected e.g. 500K or 4M")
    return int(float(match.group(1)) * {"": 1, "K": 1e3, "M": 1e6, "G": 1e9}[match.group(2).upper()])
