"""Sources: what the first stage's items are, and their versions."""
from __future__ import annotations

from pathlib import Path
from typing import Iterable

import pyarrow as pa

from manifests.hashing import sha256_json, sha256_text

VIDEO_SUFFIXES = {".mp4", ".mov", ".mkv", ".webm", ".avi", ".m4v"}


def expand_sources(sources: Iterable[str]) -> list[str]:
    """A ``.txt`` source is a list of sources, one per line (``#`` comments allowed); a
    folder stands for the video files in it."""
    out: list[str] = []
    for source in sources:
        path = Path(source)
        if path.is_dir():
            out.extend(str(p) for p in sorted(path.iterdir()) if p.suffix.lower() in VIDEO_SUFFIXES)
        elif path.suffix == ".txt" and path.is_file():
            for line in path.read_text().splitlines():
                line = line.split("#", 1)[0].strip()
                if line:
                    out.append(line)
        else:
            out.append(source)
    return list(dict.fromkeys(out))  # keep order, drop repeats


def source_version(source: str) -> str:
    """A local file's version follows its size and mtime (cheap); the scrape stage hashes
    its content, and downstream keys follow that content hash."""
    path = Path(source)
    if path.is_file():
        st = path.stat()
        return sha256_json({"path": str(path.resolve()), "size": st.st_size, "mtime_ns": st.st_mtime_ns})
    return sha256_text(source)


def source_table(sources: list[str]) -> pa.Table:
    versions = [source_version(s) for s in sources]
    return pa.table({"row_id": [sha256_text(s)[:32] for s in sources], "data_version": versions,
                     "status": ["ok"] * len(sources), "source": sources})
