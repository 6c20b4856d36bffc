"""The run lock: never won twice, never half-written, never removed under a live run."""
import importlib
import json
import multiprocessing as mp
import os
import socket
import time
import traceback
from pathlib import Path

import pytest

from pipeline import lock as lockmod
from pipeline.lock import LockedError, RunLock, unlock

HOST = socket.gethostname()
RACE_ROUNDS = 1000


def _dead_pid() -> int:
    """A pid no process can have: one past pid_max (a reaped child's pid could be reused)."""
    try:
        return int(Path("/proc/sys/kernel/pid_max").read_text()) + 1
    except OSError:
        return 999_999_999


def _write(path: Path, text: str) -> None:
    """Put ``text`` at ``path`` whole (tmp + rename), as a lock left behind would be."""
    tmp = path.with_name(path.name + ".test-tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _record(pid, host=HOST, since=0.0) -> str:
    return json.dumps({"pid": pid, "host": host, "since": since})


# -- the race: 2 processes x RACE_ROUNDS acquisitions, a stale lock present each round ----------
def _race_worker(module, workdir, me, rounds, barrier, pids, wins, holders, errors):
    try:
        locks = importlib.import_module(module)
        path = Path(workdir) / "run.lock"
        stale = _record(_dead_pid())
        pids[me] = os.getpid()
        for r in range(rounds):
            barrier.wait(60)  # this round's stale lock is in place
            try:
                locks.RunLock(Path(workdir)).acquire()  # the winner keeps it: never released
                wins[2 * r + me] = 1
            except locks.LockedError:
                pass
            barrier.wait(60)  # both have tried
            if me == 0:
                try:
                    holders[r] = json.loads(path.read_text())["pid"]
                except (OSError, ValueError, KeyError, TypeError):
                    holders[r] = -1
                _write(path, stale)
    except BaseException:  # noqa: BLE001 - reported to the test, which fails on it
        errors.put(f"worker {me}: {traceback.format_exc()}")
        barrier.abort()


def _race(workdir: Path, module: str = "pipeline.lock", rounds: int = RACE_ROUNDS) -> dict:
    """Counts of rounds where both processes won, neither won, or the lock file named someone
    other than the winner; run against any module with ``RunLock`` and ``LockedError``."""
    ctx = mp.get_context("spawn")
    workdir.mkdir(parents=True, exist_ok=True)
    _write(workdir / "run.lock", _record(_dead_pid()))
    barrier, errors = ctx.Barrier(2), ctx.Queue()
    pids, wins, holders = ctx.Array("i", 2), ctx.Array("b", 2 * rounds), ctx.Array("i", rounds)
    procs = [ctx.Process(target=_race_worker,
                         args=(module, str(workdir), me, rounds, barrier, pids, wins, holders, errors))
             for me in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(300)
    problems = []
    while not errors.empty():
        problems.append(errors.get())
    assert not problems, "\n".join(problems)
    assert all(p.exitcode == 0 for p in procs), [p.exitcode for p in procs]
    both = neither = wrong_holder = 0
    for r in range(rounds):
        won = [me for me in range(2) if wins[2 * r + me]]
        both += len(won) == 2
        neither += not won
        wrong_holder += len(won) == 1 and holders[r] != pids[won[0]]
    return {"rounds": rounds, "both": both, "neither": neither, "wrong_holder": wrong_holder}


def test_two_processes_racing_over_a_stale_lock_never_both_win(tmp_path):
    started = time.monotonic()
    stats = _race(tmp_path / "w")
    assert stats == {"rounds": RACE_ROUNDS, "both": 0, "neither": 0, "wrong_holder": 0}
    leftovers = sorted(p.name for p in (tmp_path / "w").iterdir())
    assert leftovers == ["run.lock", "run.lock.guard"]  # no temp files left behind
    assert time.monotonic() - started < 60


# -- the lock file never holds partial content ---------------------------------------------------
def _acquire_release_loop(module, workdir, n, done):
    locks = importlib.import_module(module)
    for _ in range(n):
        with locks.RunLock(Path(workdir)):
            pass
    done.set()


def _reads_while_locking(workdir: Path, module: str = "pipeline.lock", n: int = 2000) -> dict:
    """Read the lock file as fast as possible while another process takes and gives it back."""
    ctx = mp.get_context("spawn")
    workdir.mkdir(parents=True, exist_ok=True)
    done = ctx.Event()
    proc = ctx.Process(target=_acquire_release_loop, args=(module, str(workdir), n, done))
    proc.start()
    seen, bad = 0, []
    path = workdir / "run.lock"
    while not done.is_set():
        try:
            raw = path.read_bytes()
        except FileNotFoundError:
            continue
        seen += 1
        try:
            record = json.loads(raw)
            assert isinstance(record, dict) and record["pid"] == proc.pid and record["host"] == HOST
        except (ValueError, AssertionError, KeyError):
            bad.append(raw)
    proc.join(60)
    assert proc.exitcode == 0
    return {"seen": seen, "bad": len(bad), "examples": bad[:3]}


def test_the_lock_file_is_never_seen_half_written(tmp_path):
    stats = _reads_while_locking(tmp_path / "w")
    assert stats["bad"] == 0, stats
    assert stats["seen"] > 0, "the reader never saw the lock: the test proved nothing"


def test_acquire_links_a_complete_record_into_place(tmp_path, monkeypatch):
    linked, real_link = [], os.link

    def spy(src, dst, *args, **kwargs):
        linked.append((Path(dst), json.loads(Path(src).read_text())))
        return real_link(src, dst, *args, **kwargs)

    monkeypatch.setattr(lockmod.os, "link", spy)
    with RunLock(tmp_path / "w") as held:
        assert [(dst, rec["pid"], rec["host"]) for dst, rec in linked] == [(held.path, os.getpid(), HOST)]
        assert held.holder() == linked[0][1]
        assert [p.name for p in held.path.parent.iterdir() if p.name.endswith(".tmp")] == []
    assert not held.path.exists()


# -- acquire / release ---------------------------------------------------------------------------
def test_acquire_takes_over_a_dead_local_holder_and_refuses_live_or_foreign_ones(tmp_path):
    workdir = tmp_path / "w"
    workdir.mkdir()
    path = workdir / "run.lock"
    _write(path, _record(_dead_pid()))
    with RunLock(workdir) as held:
        assert held.taken_over == {"pid": _dead_pid(), "host": HOST, "since": 0.0}
        assert held.holder()["pid"] == os.getpid()
        with pytest.raises(LockedError, match="live pid .* on this host.*pipeline unlock"):
            RunLock(workdir).acquire()
    assert not path.exists()

    _write(path, _record(_dead_pid(), host="elsewhere.invalid"))
    with pytest.raises(LockedError, match=r"elsewhere\.invalid.*--force"):
        RunLock(workdir).acquire()
    assert json.loads(path.read_text())["host"] == "elsewhere.invalid"  # left alone


def test_release_removes_only_the_lock_it_created(tmp_path):
    workdir = tmp_path / "w"
    lock = RunLock(workdir).acquire()
    _write(lock.path, _record(os.getpid(), since=1.0))  # same pid, but not the record we linked
    lock.release()
    assert lock.path.exists()
    RunLock(workdir).release()  # never acquired: removes nothing
    assert lock.path.exists()


# -- garbage in the lock file --------------------------------------------------------------------
@pytest.mark.parametrize("content", ["[]", "", "{", '{"pid": "12", "host": "h"}', '{"pid": 0, "host": "h"}',
                                     '{"pid": true, "host": "h"}', '{"pid": 12}', "\udcff"])
def test_a_lock_file_holding_garbage_gives_a_clear_message(tmp_path, content):
    workdir = tmp_path / "w"
    workdir.mkdir()
    path = workdir / "run.lock"
    path.write_bytes(content.encode(errors="surrogateescape"))
    for attempt in (lambda: RunLock(workdir).acquire(), lambda: RunLock(workdir).holder(),
                    lambda: unlock(workdir)):
        with pytest.raises(LockedError) as info:
            attempt()
        message = str(info.value)
        assert str(path) in message and "does not hold a lock record" in message
        assert f"pipeline unlock --workdir {workdir} --force" in message
        assert path.exists()  # nothing was taken over or removed
    assert unlock(workdir, force=True) == {"content": content.encode(errors="surrogateescape")
                                           .decode(errors="replace")}
    assert not path.exists()
    with RunLock(workdir) as held:
        assert held.taken_over is None


# -- unlock --------------------------------------------------------------------------------------
def test_unlock_refuses_a_live_local_holder_even_with_force(tmp_path):
    workdir = tmp_path / "w"
    with RunLock(workdir) as held:
        for force in (False, True):
            with pytest.raises(LockedError, match=f"live pid {os.getpid()} on this host.*stop that run first"):
                unlock(workdir, force=force)
        assert held.holder()["pid"] == os.getpid()
    # a holder that is another live process (a sleeping child)
    child = mp.get_context("spawn").Process(target=time.sleep, args=(30,))
    child.start()
    try:
        _write(workdir / "run.lock", _record(child.pid))
        with pytest.raises(LockedError, match=f"live pid {child.pid}"):
            unlock(workdir, force=True)
        assert (workdir / "run.lock").exists()
    finally:
        child.kill()
        child.join()
    assert unlock(workdir)["pid"] == child.pid  # dead now: removed without force


def test_unlock_removes_a_dead_local_holder(tmp_path):
    workdir = tmp_path / "w"
    workdir.mkdir()
    _write(workdir / "run.lock", _record(_dead_pid(), since=5.0))
    assert unlock(workdir) == {"pid": _dead_pid(), "host": HOST, "since": 5.0}
    assert not (workdir / "run.lock").exists()


def test_unlock_removes_another_hosts_lock_only_with_force(tmp_path):
    workdir = tmp_path / "w"
    workdir.mkdir()
    _write(workdir / "run.lock", _record(os.getpid(), host="elsewhere.invalid"))
    with pytest.raises(LockedError, match=rf"elsewhere\.invalid.*make sure that run is dead.*"
                                          rf"pipeline unlock --workdir {workdir} --force"):
        unlock(workdir)
    assert (workdir / "run.lock").exists()
    assert unlock(workdir, force=True)["host"] == "elsewhere.invalid"
    assert not (workdir / "run.lock").exists()


def test_unlock_of_an_unlocked_workdir_is_none(tmp_path):
    assert unlock(tmp_path / "missing") is None
    assert not (tmp_path / "missing").exists()
    (tmp_path / "w").mkdir()
    assert unlock(tmp_path / "w") is None
