"""Content hashes. A version is a pure function of code version, params and input versions.

Canonical JSON (sorted keys, no whitespace) makes the hash independent of dict order and
of the Python process that computed it, so the same item gets the same key on any host.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any


def canonical_json(obj: Any) -> str:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        obj = dataclasses.asdict(obj)
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=False,
                      allow_nan=False, default=_jsonable)


def _jsonable(value: Any) -> Any:
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, (set, frozenset)):
        return sorted(value)
    if hasattr(value, "item"):  # numpy scalars
        return value.item()
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")


def sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_json(obj: Any) -> str:
    return sha256_text(canonical_json(obj))


def sha256_file(path: str | Path, chunk_size: int = 1 << 20) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(chunk_size):
            digest.update(chunk)
    return digest.hexdigest()


class ItemKeyer:
    """Computes item keys for one stage configuration.

    key = sha256(canonical_json({stage, code_version, params, libraries, input})). The JSON
    around the input version is the same for every item of a run, so it is built once and
    only the input is spliced in: 100k keys cost ~0.1 s instead of 100k json.dumps calls.
    The result is byte-identical to ``sha256_json`` of the full dict (tested).
    """

    def __init__(self, stage: str, code_version: str, params: Any, libraries: dict[str, str]):
        marker = "\x00INPUT\x00"
        doc = canonical_json({"stage": stage, "code_version": code_version, "params": params,
                              "libraries": libraries, "input": marker})
        self._prefix, self._suffix = doc.split(json.dumps(marker), 1)

    def key(self, input_version: str) -> str:
        return sha256_text(self._prefix + json.dumps(input_version) + self._suffix)
