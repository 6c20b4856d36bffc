"""The labels file: one Parquet file, appended to under a lock, replaced atomically.

Columns: ``reconstruction_id`` (the sfm row id), ``clip_id``, ``label`` (``correct`` /
``incorrect`` / ``skip``), ``annotator``, ``labeled_at`` (ISO 8601, UTC), ``ukf_score``
(the score the annotator was shown). ``pipeline calibrate --labels`` reads it as is.

Every append takes an exclusive ``flock`` on ``<file>.lock``, reads the file, adds the
row, writes a temporary file and renames it over the old one: two annotators (two
servers) writing at once serialise on the lock and lose nothing, and a kill leaves the
old file or the new one, never half of one.
"""
from __future__ import annotations

import fcntl
from contextlib import contextmanager
from datetime import UTC, datetime
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from manifests.store import atomic_write_bytes

SCHEMA = pa.schema([("reconstruction_id", pa.string()), ("clip_id", pa.string()),
                    ("label", pa.string()), ("annotator", pa.string()),
                    ("labeled_at", pa.string()), ("ukf_score", pa.float64())])
LABELS = ("correct", "incorrect", "skip")


class LabelStore:
    schema = SCHEMA
    """The file's columns (a subclass with other rows sets its own)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)

    @contextmanager
    def _locked(self):
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path.with_name(self.path.name + ".lock"), "a") as fh:
            fcntl.flock(fh, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(fh, fcntl.LOCK_UN)

    def read(self) -> pa.Table:
        if not self.path.exists():
            return self.schema.empty_table()
        return pq.read_table(self.path).cast(self.schema)

    def _append_row(self, row: dict, check=None) -> dict:
        """Under the lock: read, add ``row``, write a temporary file and rename it over.
        ``check(table)``, called under the lock on what is stored, may raise to refuse the
        row (so a check and the append cannot be split by another writer)."""
        with self._locked():
            stored = self.read()
            if check is not None:
                check(stored)
            table = pa.concat_tables([stored, pa.Table.from_pylist([row], schema=self.schema)])
            sink = pa.BufferOutputStream()
            pq.write_table(table, sink)
            atomic_write_bytes(self.path, sink.getvalue().to_pybytes())
        return row

    def append(self, reconstruction_id: str, label: str, annotator: str, clip_id: str | None = None,
               ukf_score: float | None = None) -> dict:
        if label not in LABELS:
            raise ValueError(f"label must be one of {LABELS}, got {label!r}")
        if not annotator:
            raise ValueError("an annotator name is required")
        row = {"reconstruction_id": reconstruction_id, "clip_id": clip_id, "label": label,
               "annotator": annotator, "ukf_score": ukf_score,
               "labeled_at": datetime.now(UTC).isoformat(timespec="milliseconds")}
        return self._append_row(row)

    def labeled_ids(self) -> set[str]:
        return set(self.read()["reconstruction_id"].to_pylist())
