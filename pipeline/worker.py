"""What runs on a worker: one ``Task`` in, its finished manifest rows out. Never raises.

``run_item`` calls the stage (retrying transient failures with backoff), turns anything
unforeseen into a failed row, publishes the item's staged files under its item-key
folder, and attaches the base columns. ``watch_parent`` makes a worker process exit when
the run that started it is gone, so a killed run leaves nothing running.
"""
from __future__ import annotations

import os
import shutil
import socket
import threading
import time
import traceback
import uuid
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from manifests.hashing import sha256_json, sha256_text
from pipeline.config import RunConfig
from pipeline.stage import Context, Result, Row, Stage, fail


@dataclass
class Task:
    """One unit of work shipped to an executor: picklable, self-contained."""

    stage: Stage
    params: Any
    item_key: str
    input_row: dict
    workdir: str
    columns: tuple[str, ...] = ()
    """Every payload column of the stage's manifest (own and carried)."""
    unversioned: frozenset[str] = frozenset()
    """Columns (own and carried) left out of ``data_version``."""
    max_attempts: int = RunConfig.max_attempts
    backoff_s: float = RunConfig.retry_backoff_s


def row_id(item_key: str, index: int) -> str:
    return sha256_text(f"{item_key}:{index}")[:32]


def data_version(stage: str, payload: dict, unversioned: frozenset[str]) -> str:
    """Hash of a row's content: what downstream item keys follow."""
    return sha256_json({"stage": stage, **{k: v for k, v in payload.items() if k not in unversioned}})


def finish_rows(task: Task, result: Result, attempt: int, elapsed: float) -> list[dict]:
    """Carried columns and base columns around each payload. A failed item still leaves
    one row, carrying what of its input fits the manifest, so the failure names its item."""
    host = f"{socket.gethostname()}:{os.getpid()}"
    now = datetime.now(timezone.utc).isoformat(timespec="seconds")
    carried = {k: task.input_row.get(k) for k in task.stage.carry}
    if result.failed:
        base = {k: v for k, v in task.input_row.items() if k in task.columns}
        rows = [Row(base, "failed", None, result.error_class, result.error_message)]
    else:
        rows = result.rows or [Row({}, "dropped", "no output")]
    out = []
    for index, row in enumerate(rows):
        payload = {**carried, **row.payload}
        out.append({
            **payload,
            "item_key": task.item_key,
            "row_index": index,
            "row_id": row_id(task.item_key, index),
            "input_id": task.input_row.get("row_id"),
            "data_version": data_version(task.stage.name, payload, task.unversioned),
            "status": row.status,
            "reason": row.reason if row.status == "dropped" else None,
            "error_class": row.error_class if row.status == "failed" else None,
            "error_message": row.error_message if row.status == "failed" else None,
            "attempt": attempt,
            "host": host,
            "elapsed_s": round(elapsed, 4),
            "finished_at": now,
        })
    return out


def publish(staging: Path, final: Path) -> None:
    """Move an item's staged folder into place. The same key always yields the same
    content, so an existing folder (a run killed after publishing, before committing its
    rows) is replaced, never merged."""
    if not staging.exists():
        return
    final.parent.mkdir(parents=True, exist_ok=True)
    if final.exists():
        trash = final.with_name(f".old-{final.name}-{uuid.uuid4().hex[:8]}")
        os.replace(final, trash)
        shutil.rmtree(trash, ignore_errors=True)
    os.replace(staging, final)


def run_item(task: Task) -> list[dict]:
    """Run one item to a list of finished rows. Never raises."""
    started = time.perf_counter()
    result = fail("NotRun", "no attempt made")
    attempt = 0
    for attempt in range(1, task.max_attempts + 1):
        ctx = Context(workdir=Path(task.workdir), stage=task.stage.name, item_key=task.item_key,
                      attempt=attempt)
        staging = ctx.workdir / "media" / ctx.stage / ".staging" / ctx._attempt_name()
        scratch = ctx.workdir / "scratch" / ctx.stage / ctx._attempt_name()
        try:
            result = task.stage.process(task.input_row, task.params, ctx)
            if not isinstance(result, Result):
                result = fail("StageContractError",
                              f"{task.stage.name}.process returned {type(result).__name__}")
            if not result.failed:
                publish(staging, ctx.output_dir)
        except Exception as exc:  # noqa: BLE001 - errors are values here
            tb = traceback.extract_tb(exc.__traceback__)
            where = f" at {Path(tb[-1].filename).name}:{tb[-1].lineno}" if tb else ""
            result = fail(type(exc).__name__, f"{exc}{where}")
        finally:
            shutil.rmtree(scratch, ignore_errors=True)
            shutil.rmtree(staging, ignore_errors=True)
        if not (result.failed and result.transient):
            break
        if attempt < task.max_attempts:
            time.sleep(task.backoff_s * 2 ** (attempt - 1))
    return finish_rows(task, result, attempt, time.perf_counter() - started)


def crashed_rows(task: Task, message: str) -> list[dict]:
    """The rows for an item whose worker process died under it (segfault, OOM kill)."""
    return finish_rows(task, fail("crashed", message), task.max_attempts, 0.0)


# -- no orphans ----------------------------------------------------------------------------
def die_with_parent() -> None:
    """Linux: this process gets SIGKILL when the thread that forked it dies. For direct
    children (COLMAP) of a worker's main thread; see ``watch_parent`` for pool workers."""
    try:
        import ctypes
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, 9)  # PR_SET_PDEATHSIG, SIGKILL
    except (OSError, AttributeError):
        pass


def watch_parent(run_pid: int, interval_s: float = 0.2) -> None:
    """Pool-worker initializer: exit as soon as the run's process is gone. A pool's
    worker may be forked by a helper thread (PDEATHSIG would follow that thread, not the
    run), so a daemon thread polls the parent pid; children started with
    ``die_with_parent`` die with the worker."""
    if os.getppid() != run_pid:  # started through an intermediary: follow the run itself
        def gone() -> bool:
            try:
                os.kill(run_pid, 0)
                return False
            except ProcessLookupError:
                return True
            except PermissionError:
                return False
    else:
        def gone() -> bool:
            return os.getppid() != run_pid

    def loop():
        while not gone():
            time.sleep(interval_s)
        os._exit(70)

    threading.Thread(target=loop, name="watch-parent", daemon=True).start()


def joblib_workers_follow_this_process():
    """A ``joblib.parallel_config`` under which every ``Parallel`` on loky (joblib's
    default, used by ``sim`` for scenes and episodes) starts its workers with
    ``watch_parent`` on this process: a ``kill -9`` of the command leaves no worker
    finishing a scene nobody will collect. The CLI wraps each command in it; ``sim``
    itself does not know about it (it may not import ``pipeline``)."""
    from joblib import parallel_config

    return parallel_config(backend="loky", initializer=watch_parent, initargs=(os.getpid(),))
