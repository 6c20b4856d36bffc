"""The stage contract.

A stage is a class with a name, one upstream stage (``None`` for the first, which reads
the configured sources), a params dataclass whose field docstrings become the CLI help,
a ``code_version`` to bump when its output would change, the libraries whose versions
enter its item keys, its typed output columns, and ``process``: one input row in, a
``Result`` out. Errors are values (video2dataset style): ``process`` returns ``fail(...)``
for what it foresees, and the worker turns anything it did not foresee into a failed row
too, so one bad item never takes a batch down.

What a stage passes on: its own ``columns``, plus the upstream columns it names in
``carry`` (copied from the input row by the worker, so a stage never copies its
upstream's column dict). ``unversioned`` columns (paths, timings) are stored but left
out of the row's ``data_version``: recomputing the same content elsewhere or more slowly
must not re-run everything downstream. A row that points at a file also stores the
file's content hash in a versioned column.

Files: an item writes only into ``ctx.staging_dir()``; when it succeeds the worker
renames that folder to ``ctx.output_dir``, a folder named by the item key (two items
never share it, and a reader never sees half of it). Rows record paths under
``ctx.output_dir``. ``ctx.scratch_dir()`` is per item and attempt and deleted afterwards.
"""
from __future__ import annotations

import os
import uuid
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any, ClassVar

import pyarrow as pa

STATUSES = ("ok", "dropped", "failed")


@dataclass
class Row:
    """One output row: its payload and its status (the one place a status is set)."""

    payload: dict
    status: str = "ok"
    reason: str | None = None
    error_class: str | None = None
    error_message: str | None = None


@dataclass
class Result:
    """What ``Stage.process`` returns for one item: rows, or a failure of the whole item."""

    rows: list[Row] = field(default_factory=list)
    error_class: str | None = None
    error_message: str | None = None
    transient: bool = False
    """A transient failure (rate limit, network blip) is retried with backoff."""

    @property
    def failed(self) -> bool:
        return self.error_class is not None


def ok(payloads: list[dict | Row]) -> Result:
    return Result(rows=[p if isinstance(p, Row) else Row(dict(p)) for p in payloads])


def drop(reason: str, payload: dict | None = None) -> Result:
    return Result(rows=[Row(dict(payload or {}), "dropped", reason)])


def fail(error_class: str, message: str, transient: bool = False) -> Result:
    return Result(error_class=error_class, error_message=message, transient=transient)


def dropped(payload: dict, reason: str) -> Row:
    """A dropped row among the rows of an item (e.g. one clip too short)."""
    return Row(dict(payload), "dropped", reason)


def failed(payload: dict, error_class: str, message: str) -> Row:
    """A failed row among the rows of an item (e.g. one video of a playlist)."""
    return Row(dict(payload), "failed", None, error_class, message)


@dataclass
class Context:
    """What a stage may touch besides its input row."""

    workdir: Path
    stage: str = "stage"
    item_key: str = "0" * 64
    attempt: int = 1
    _run: str = field(default_factory=lambda: uuid.uuid4().hex[:8])

    @property
    def output_dir(self) -> Path:
        """Where this item's files live once it succeeded (named by the item key)."""
        return self.workdir / "media" / self.stage / self.item_key[:2] / self.item_key

    def staging_dir(self) -> Path:
        """Write the item's files here; the worker renames it to ``output_dir``."""
        path = self.workdir / "media" / self.stage / ".staging" / self._attempt_name()
        path.mkdir(parents=True, exist_ok=True)
        return path

    def scratch_dir(self) -> Path:
        """Temporary files of this attempt (deleted when the item ends)."""
        path = self.workdir / "scratch" / self.stage / self._attempt_name()
        path.mkdir(parents=True, exist_ok=True)
        return path

    def shared_dir(self, name: str) -> Path:
        """A content-addressed store shared by items (files named by their hash)."""
        path = self.workdir / "media" / name
        path.mkdir(parents=True, exist_ok=True)
        return path

    def _attempt_name(self) -> str:
        # key + attempt + pid + nonce: a straggler of a killed run never shares a folder
        return f"{self.item_key[:32]}-a{self.attempt}-{os.getpid()}-{self._run}"


@dataclass
class NoParams:
    pass


class Stage:
    name: ClassVar[str]
    upstream: ClassVar[str | None] = None
    code_version: ClassVar[str] = "1"
    Params: ClassVar[type] = NoParams
    libraries: ClassVar[tuple[str, ...]] = ()
    columns: ClassVar[dict[str, pa.DataType]] = {}
    carry: ClassVar[tuple[str, ...]] = ()
    """Upstream columns copied into every output row."""
    unversioned: ClassVar[frozenset[str]] = frozenset()
    """Own columns left out of ``data_version`` (paths, timings)."""
    resources: ClassVar[dict[str, float]] = {}
    """Dask worker resources one task of this stage holds (e.g. ``{"sfm": 1}``)."""

    def process(self, row: dict, params: Any, ctx: Context) -> Result:
        raise NotImplementedError

    def finalize(self, view: pa.Table, params: Any, workdir: Path, log=print) -> None:
        """Called after the stage ran, with its current rows (e.g. to export a dataset)."""

    def library_versions(self) -> dict[str, str]:
        return {name: library_version(name) for name in self.libraries}


def library_version(name: str) -> str:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return "absent"
