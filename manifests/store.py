"""Sharded Parquet manifests that survive ``kill -9`` at any instant.

A stage's manifest is a folder of parts. A part is written in two atomic steps (Luigi's
``atomic_file``: temp file, fsync, ``os.replace``): first ``part-SEQ-ID.parquet``, then its
commit marker ``_part-SEQ-ID.commit`` (the ``_`` prefix makes Parquet readers such as
``pd.read_parquet(folder)`` skip it). Readers only trust parts that have a marker, so a
half-written part is never visible; an orphan is removed the next time a run opens the
store. Every row carries the ``item_key`` of the work that produced it. When an item is
re-run (``--retry-failed``) its new rows land in a later part, and readers keep, for each
item, only the rows of its latest part: no lost and no duplicated rows. ``read`` gives
exactly those rows for any workdir and stage, without knowing the stage's columns.
"""
from __future__ import annotations

import json
import os
import re
import uuid
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from manifests.schema import arrow_schema

_PART = re.compile(r"^part-(\d{8})-([0-9a-f]{8})\.parquet$")


def _marker(part: Path) -> Path:
    return part.with_name(f"_{part.stem}.commit")


def _committed(part: Path) -> bool:
    # part-….commit (no underscore) is the marker name of workdirs written before
    return _marker(part).exists() or part.with_suffix(".commit").exists()


def conform(table: pa.Table, schema: pa.Schema) -> pa.Table:
    """A part in the given schema: missing columns null, extra ones dropped (a part
    written by an older version of the stage stays readable)."""
    columns = [table[f.name].cast(f.type) if f.name in table.column_names
               else pa.nulls(table.num_rows, f.type) for f in schema]
    return pa.Table.from_arrays(columns, schema=schema)


def read(workdir: str | Path, stage: str) -> pa.Table:
    """Every item's latest committed rows of one stage's manifest (all params ever run).
    ``pipeline show STAGE --json`` gives the rows of the current params only."""
    root = Path(workdir) / "manifests" / stage
    parts = sorted(p for p in root.iterdir() if _PART.match(p.name) and _committed(p)) \
        if root.exists() else []
    if not parts:
        return pa.table({})
    tables = [pq.read_table(p) for p in parts]
    schema = pa.unify_schemas([t.schema for t in tables], promote_options="permissive")
    return ManifestStore.latest([conform(t, schema) for t in tables], schema)


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_bytes(path: Path, data: bytes, durable: bool = True) -> None:
    """Write to a temporary name, then rename: a reader sees the old file or the whole
    new one. ``durable`` also fsyncs file and folder (skip it for content-addressed
    files, whose name lets a reader check them)."""
    tmp = path.with_name(f".tmp-{uuid.uuid4().hex}-{path.name}")
    with open(tmp, "wb") as fh:
        fh.write(data)
        if durable:
            fh.flush()
            os.fsync(fh.fileno())
    os.replace(tmp, path)
    if durable:
        fsync_dir(path.parent)


class ManifestStore:
    """All committed rows of one stage."""

    def __init__(self, root: Path, columns: dict[str, pa.DataType]):
        self.root = Path(root)
        self.schema = arrow_schema(columns)
        self._cache: tuple[tuple, pa.Table] | None = None

    # -- writing -------------------------------------------------------------------------
    def recover(self) -> list[str]:
        """Delete temp files and parts without a commit marker (only call under the run lock)."""
        removed = []
        if not self.root.exists():
            return removed
        for path in self.root.iterdir():
            orphan = path.name.startswith(".tmp-") or (
                path.suffix == ".parquet" and not _committed(path))
            if orphan:
                path.unlink(missing_ok=True)
                removed.append(path.name)
        return removed

    def _next_seq(self) -> int:
        seqs = [int(m.group(1)) for p in self.root.iterdir() if (m := _PART.match(p.name))]
        return max(seqs, default=0) + 1

    def append(self, rows: list[dict]) -> Path | None:
        if not rows:
            return None
        self.root.mkdir(parents=True, exist_ok=True)
        table = pa.Table.from_pylist(rows, schema=self.schema)
        sink = pa.BufferOutputStream()
        pq.write_table(table, sink, compression="zstd")
        name = f"part-{self._next_seq():08d}-{uuid.uuid4().hex[:8]}"
        part = self.root / f"{name}.parquet"
        atomic_write_bytes(part, sink.getvalue().to_pybytes())
        items = len({r["item_key"] for r in rows})
        marker = {"rows": len(rows), "items": items, "bytes": part.stat().st_size}
        atomic_write_bytes(_marker(part), json.dumps(marker).encode())
        self._cache = None
        return part

    # -- reading -------------------------------------------------------------------------
    def committed_parts(self) -> list[Path]:
        if not self.root.exists():
            return []
        parts = [p for p in self.root.iterdir() if _PART.match(p.name) and _committed(p)]
        return sorted(parts)

    def read(self) -> pa.Table:
        """Every item's latest rows (the history of all params ever run included)."""
        parts = self.committed_parts()
        signature = tuple((p.name, p.stat().st_size) for p in parts)
        if self._cache and self._cache[0] == signature:
            return self._cache[1]
        table = self.latest([conform(pq.read_table(p), self.schema) for p in parts], self.schema)
        self._cache = (signature, table)
        return table

    @staticmethod
    def latest(tables: list[pa.Table], schema: pa.Schema) -> pa.Table:
        """Concatenate parts (oldest first), keeping each item's rows of its latest part."""
        kept, seen = [], pa.array([], pa.string())
        for table in reversed(tables):  # newest first: a later part supersedes an item
            if len(seen):
                table = table.filter(pc.invert(pc.is_in(table["item_key"], value_set=seen)))
            kept.append(table)
            seen = pa.concat_arrays([seen, pc.unique(table["item_key"])])
        return pa.concat_tables(kept[::-1]) if kept else schema.empty_table()

    def view(self, item_keys) -> pa.Table:
        """Rows of exactly these items (the current run's), in a stable order."""
        table = self.read()
        keys = item_keys if isinstance(item_keys, pa.Array) else pa.array(list(item_keys), pa.string())
        picked = table.filter(pc.is_in(table["item_key"], value_set=keys))
        return picked.sort_by([("item_key", "ascending"), ("row_index", "ascending")])

