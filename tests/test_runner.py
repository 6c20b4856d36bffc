import os
import socket

import pytest

from manifests.schema import VOLATILE_COLUMNS
from pipeline.config import RunConfig
from pipeline.lock import LockedError, RunLock
from pipeline.runner import Pipeline
from pipeline.testing import EchoSource, Upper


def _pipe(tmp_path, sources, workers=1, **stages):
    config = RunConfig(workdir=str(tmp_path / "w"), sources=sources, workers=workers,
                       max_attempts=2, retry_backoff_s=0.01, stages=stages)
    return Pipeline([EchoSource(), Upper()], config)


def quiet(*args):
    pass


def stable_rows(table):
    drop = set(VOLATILE_COLUMNS) | {"pid"}
    rows = [{k: v for k, v in r.items() if k not in drop} for r in table.to_pylist()]
    return sorted(rows, key=lambda r: r["row_id"])


def test_errors_are_rows_and_a_second_run_does_nothing(tmp_path):
    pipe = _pipe(tmp_path, ["a", "drop:b", "fail:c", "flaky:d"])
    first = {s.name: s for s in pipe.run(progress=False, log=quiet)}
    assert first["echo"].ran == 4 and first["echo"].statuses == {"ok": 2, "dropped": 1, "failed": 1}
    rows = {r["value"] or r["error_message"]: r for r in pipe.current_view("echo").to_pylist()}
    assert rows["flaky:d"]["attempt"] == 2 and rows["flaky:d"]["status"] == "ok"
    failed = next(r for r in pipe.current_view("echo").to_pylist() if r["status"] == "failed")
    assert failed["error_class"] == "ValueError" and "fail:c" in failed["error_message"]
    assert failed["host"].startswith(socket.gethostname())
    assert first["upper"].ran == 2  # only ok rows flow downstream
    assert sorted(pipe.current_view("upper")["value"].to_pylist()) == ["A", "FLAKY:D"]

    again = pipe.run(progress=False, log=quiet)
    assert [s.ran for s in again] == [0, 0]
    assert [s.cached for s in again] == [4, 2]


def test_retry_failed_reruns_only_failed_items(tmp_path):
    pipe = _pipe(tmp_path, ["a", "fail:c"])
    pipe.run(progress=False, log=quiet)
    before = stable_rows(pipe.current_view("echo"))
    rerun = pipe.run(retry_failed=True, progress=False, log=quiet)
    assert rerun[0].ran == 1 and rerun[0].cached == 1
    after = pipe.current_view("echo")
    assert len(after) == 2  # the retry replaced the failed row, it did not add one
    assert stable_rows(after) == before


def test_changing_a_param_reruns_that_stage_and_downstream_only(tmp_path):
    pipe = _pipe(tmp_path, ["a", "b"])
    pipe.run(progress=False, log=quiet)
    changed = _pipe(tmp_path, ["a", "b", "c"], echo={"salt": "x"})
    ran = {s.name: s.ran for s in changed.run(progress=False, log=quiet)}
    # echo rows' content is unchanged for a and b, so upper reuses them: only c is new
    assert ran == {"echo": 3, "upper": 1}
    assert sorted(changed.current_view("upper")["value"].to_pylist()) == ["A", "B", "C"]
    # going back to the old params is free: those items are still in the manifest
    back = _pipe(tmp_path, ["a", "b"])
    assert [s.ran for s in back.run(progress=False, log=quiet)] == [0, 0]


def test_until_and_only_and_dry_run_plan(tmp_path):
    pipe = _pipe(tmp_path, ["a", "b"])
    assert [s.name for s in pipe.run(until="echo", progress=False, log=quiet)] == ["echo"]
    plans = pipe.plan()
    assert [(p.stage.name, p.cached, len(p.todo)) for p in plans] == [("echo", 2, 0), ("upper", 0, 2)]
    only = pipe.run(only="upper", progress=False, log=quiet)
    assert [(s.name, s.ran) for s in only] == [("upper", 2)]


def test_local_pool_turns_a_dying_worker_into_a_crashed_row(tmp_path):
    pipe = _pipe(tmp_path, ["a", "b", "crash:boom", "c", "d", "e"], workers=2)
    [echo, upper] = pipe.run(progress=False, log=quiet)
    assert echo.ran == 6 and echo.statuses == {"ok": 5, "failed": 1}
    crashed = [r for r in pipe.current_view("echo").to_pylist() if r["status"] == "failed"]
    assert len(crashed) == 1 and crashed[0]["error_class"] == "crashed"
    pids = {r["pid"] for r in pipe.current_view("echo").to_pylist() if r["pid"]}
    assert os.getpid() not in pids  # the work ran in worker processes
    assert upper.ran == 5


def test_lock_refuses_a_live_holder_and_takes_over_a_dead_one(tmp_path):
    workdir = tmp_path / "w"
    with RunLock(workdir):
        with pytest.raises(LockedError) as info:
            _pipe(tmp_path, ["a"]).run(progress=False, log=quiet)
        assert "pipeline unlock" in str(info.value)
    # a lock left by a dead process on this host is stale
    (workdir / "run.lock").write_text(f'{{"pid": 999999999, "host": "{socket.gethostname()}", "since": 0}}')
    notes = []
    _pipe(tmp_path, ["a"]).run(progress=False, log=notes.append)
    assert any("stale lock" in n for n in notes)
    assert not (workdir / "run.lock").exists()
