"""The stage contract.

A stage is a class with a name, one upstream stage (``None`` for the first, which reads
the configured sources), a params dataclass whose field docstrings become the CLI help,
a ``code_version`` to bump when its output would change, the libraries whose versions
enter its item keys, its typed output columns, and ``process``: one input row in, a
``Result`` out. Errors are values (video2dataset style): ``process`` returns ``fail(...)``
for what it foresees, and ``run_item`` turns anything it did not foresee into a failed
row too, so one bad item never takes a batch down.
"""
from __future__ import annotations

import dataclasses
import os
import socket
import time
import traceback
from dataclasses import dataclass, field
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any, ClassVar

import pyarrow as pa

from manifests.hashing import sha256_json, sha256_text


@dataclass
class Result:
    """What ``Stage.process`` returns for one item."""

    status: str  # "ok" | "dropped" | "failed"
    rows: list[dict] = field(default_factory=list)
    """Payload rows. A row may carry its own ``status='dropped'`` and ``reason`` (e.g. one
    clip too short among the clips of a video)."""
    reason: str | None = None
    error_class: str | None = None
    error_message: str | None = None
    transient: bool = False
    """A transient failure (rate limit, network blip) is retried with backoff."""


def ok(rows: list[dict]) -> Result:
    return Result("ok", rows=list(rows))


def drop(reason: str, row: dict | None = None) -> Result:
    return Result("dropped", rows=[row] if row else [], reason=reason)


def fail(error_class: str, message: str, transient: bool = False) -> Result:
    return Result("failed", error_class=error_class, error_message=message, transient=transient)


@dataclass
class Context:
    """What a stage may touch besides its input row."""

    workdir: Path
    attempt: int = 1

    def media_dir(self, stage: str) -> Path:
        path = self.workdir / "media" / stage
        path.mkdir(parents=True, exist_ok=True)
        return path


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


@dataclass
class Task:
    """One unit of work shipped to an executor: picklable, self-contained."""

    stage: Stage
    params: Any
    item_key: str
    input_row: dict
    workdir: str
    max_attempts: int = 3
    backoff_s: float = 2.0


def row_id(item_key: str, index: int) -> str:
    return sha256_text(f"{item_key}:{index}")[:32]


def finish_rows(task: Task, result: Result, attempt: int, elapsed: float) -> list[dict]:
    """Attach the base columns; a result with no rows still leaves one status row."""
    host = f"{socket.gethostname()}:{os.getpid()}"
    now = datetime.now(timezone.utc).isoformat(timespec="seconds")
    # A result without rows still leaves one status row, carrying whatever of the input
    # fits this stage's columns (source, video_id, clip_id…) so the failure names its item.
    rows = result.rows or [{k: v for k, v in task.input_row.items() if k in task.stage.columns}]
    out = []
    for index, payload in enumerate(rows):
        payload = dict(payload)
        status = payload.pop("status", None) or result.status
        reason = payload.pop("reason", None) or (result.reason if status == "dropped" else None)
        error_class = payload.pop("error_class", None) or (
            result.error_class if status == "failed" else None)
        error_message = payload.pop("error_message", None) or (
            result.error_message if status == "failed" else None)
        out.append({
            **payload,
            "item_key": task.item_key,
            "row_index": index,
            "row_id": row_id(task.item_key, index),
            "input_id": task.input_row.get("row_id"),
            "data_version": sha256_json({"stage": task.stage.name, **payload}),
            "status": status,
            "reason": reason,
            "error_class": error_class,
            "error_message": error_message,
            "attempt": attempt,
            "host": host,
            "elapsed_s": round(elapsed, 4),
            "finished_at": now,
        })
    return out


def run_item(task: Task) -> list[dict]:
    """Run one item to a list of finished rows. Never raises."""
    started = time.perf_counter()
    ctx = Context(workdir=Path(task.workdir))
    result = fail("NotRun", "no attempt made")
    for attempt in range(1, task.max_attempts + 1):
        ctx.attempt = attempt
        try:
            result = task.stage.process(task.input_row, task.params, ctx)
            if not isinstance(result, Result):
                result = fail("StageContractError",
                              f"{task.stage.name}.process returned {type(result).__name__}")
        except Exception as exc:  # noqa: BLE001 - errors are values here
            tb = traceback.extract_tb(exc.__traceback__)
            where = f" at {Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else ""
            result = fail(type(exc).__name__, f"{exc}{where}")
        if not (result.status == "failed" and result.transient):
            break
        if attempt < task.max_attempts:
            time.sleep(task.backoff_s * 2 ** (attempt - 1))
    return finish_rows(task, result, attempt, time.perf_counter() - started)


def crashed_rows(task: Task, message: str) -> list[dict]:
    """The rows for an item whose worker process died under it (segfault, OOM kill)."""
    return finish_rows(task, fail("crashed", message), task.max_attempts, 0.0)


def params_dict(params: Any) -> dict:
    return dataclasses.asdict(params) if dataclasses.is_dataclass(params) else dict(params)

