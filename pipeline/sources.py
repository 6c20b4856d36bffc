"""Sources: what the first stage's items are, and their versions."""
from __future__ import annotations

import json
import os
import re
import stat
import sys
from pathlib import Path
from typing import Any, Callable, Iterable

import pyarrow as pa

from manifests.hashing import sha256_json, sha256_text

VIDEO_SUFFIXES = {".mp4", ".mov", ".mkv", ".webm", ".avi", ".m4v"}


SCHEME = re.compile(r"^[a-z][a-z0-9+.-]*:")
"""A URL scheme or yt-dlp prefix (``https:``, ``ytsearch5:``): the same rule as the scrape
stage's, which sends everything else that is not a local file to a YouTube search."""
LIST_SUFFIX = ".txt"


def looks_local(source: str) -> bool:
    """Whether ``source`` is meant as a local path: no ``scheme:`` prefix, and it contains a
    path separator, starts with ``.``, ``~`` or ``/``, or ends in a video or ``.txt``
    suffix. ``videos/clip``, ``./clip``, ``~/clip.mp4``, ``clip.mp4`` are paths; ``clip``,
    ``cinematic drone`` and ``ytsearch5:drone`` are not."""
    if SCHEME.match(source):
        return False
    seps = {os.sep, os.altsep or os.sep}
    return (any(sep in source for sep in seps) or source.startswith((".", "~", "/"))
            or Path(source).suffix.lower() in VIDEO_SUFFIXES | {LIST_SUFFIX})


def _warn_stderr(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr)


def expand_sources(sources: Iterable[str], warn: Callable[[str], Any] | None = None) -> list[str]:
    """The first stage's sources, expanded. Each source, in this order:

    * ``scheme:…`` (``https://…``, ``ytsearch5:query``): kept as it is;
    * an existing folder: the video files in it (sorted); a folder with none is not an
      error, but ``warn`` is called with a message saying so;
    * an existing ``.txt`` file: a list of sources, one per line (``#`` comments allowed),
      each expanded by these same rules;
    * another existing file: kept (``~`` expanded);
    * anything that looks like a local path (``looks_local``: has a ``/``, starts with
      ``.``/``~``/``/``, or has a video or ``.txt`` suffix) but does not exist: kept, and
      the scrape stage makes it a failed row "no such file or folder" (one missing file
      must not stop a batch, nor become a YouTube search). A search that contains ``/``
      must be written ``ytsearchN:…``;
    * the rest (``cinematic drone footage``, ``clip``): plain text, searched on YouTube.

    ``sources`` must be a list: a bare string raises ``ValueError`` (it would otherwise be
    iterated character by character). ``warn`` defaults to printing ``warning: …`` on
    stderr. Repeats are dropped, order kept."""
    if isinstance(sources, (str, bytes)):
        raise ValueError(f"sources must be a list of strings, not one string: "
                         f"write sources = [{json.dumps(sources if isinstance(sources, str) else sources.decode())}]")
    out: list[str] = []
    for source in sources:
        _expand(source, out, warn or _warn_stderr, frozenset(), "")
    return list(dict.fromkeys(out))  # keep order, drop repeats


def _expand(source: Any, out: list[str], warn: Callable[[str], Any], lists: frozenset[Path],
            where: str) -> None:
    if not isinstance(source, str):
        raise ValueError(f"{where}source {source!r} is not a string")
    if not source.strip():
        raise ValueError(f"{where}empty source")
    if SCHEME.match(source):
        out.append(source)
        return
    path = Path(source).expanduser() if source.startswith("~") else source
    # one os.stat instead of pathlib's is_dir/is_file: a 100k-item resume expands every
    # source (README "Benchmarks": the no-op resume)
    kind = _file_kind(path)
    if kind == "dir":
        path = Path(path)
        videos = [str(p) for p in sorted(path.iterdir())
                  if p.suffix.lower() in VIDEO_SUFFIXES and p.is_file()]
        if not videos:
            warn(f"{where}{source}: folder has no video files "
                 f"({', '.join(sorted(VIDEO_SUFFIXES))}); it adds no items")
        out.extend(videos)
    elif kind == "file" and os.path.splitext(path)[1].lower() == LIST_SUFFIX:
        path = Path(path)
        resolved = path.resolve()
        if resolved in lists:
            raise ValueError(f"{where}{source}: list file includes itself")
        for number, line in enumerate(path.read_text().splitlines(), 1):
            line = line.split("#", 1)[0].strip()
            if line:
                _expand(line, out, warn, lists | {resolved}, f"{source}:{number}: ")
    elif kind == "file":
        out.append(str(path) if source.startswith("~") else source)
    else:
        out.append(source)  # a missing local path (a failed row) or a YouTube search


def _stat(path) -> os.stat_result | None:
    try:
        return os.stat(path)
    except (OSError, ValueError):  # missing, unreadable, or not a path at all (NUL byte)
        return None


def _file_kind(path) -> str | None:
    """"dir", "file" (a regular file, symlinks followed) or None, like pathlib's
    ``is_dir`` / ``is_file`` but with one system call."""
    st = _stat(path)
    if st is None:
        return None
    return "dir" if stat.S_ISDIR(st.st_mode) else "file" if stat.S_ISREG(st.st_mode) else None


def source_version(source: str) -> str:
    """A local file's version follows its size and mtime (cheap); the scrape stage hashes
    its content, and downstream keys follow that content hash."""
    st = _stat(source)
    if st is not None and stat.S_ISREG(st.st_mode):
        return sha256_json({"path": str(Path(source).resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns})
    return sha256_text(source)


def source_table(sources: list[str]) -> pa.Table:
    versions = [source_version(s) for s in sources]
    return pa.table({"row_id": [sha256_text(s)[:32] for s in sources], "data_version": versions,
                     "status": ["ok"] * len(sources), "source": sources})
