"""One run per workdir. The lock file ``run.lock`` says who holds it (pid, host, since when)
and, for a pipeline run, what that run runs (``run``: its sources and stage params, see
``Pipeline.run``), so that ``pipeline status`` beside a live run can describe it.

Two runs in one workdir would interleave their manifest writes (and each would record the
other's in-flight items as failed), so the lock must never be won twice, and must never be
removed while its holder runs:

* **Creation is atomic.** The record is written completely to a temp file in the same folder and
  then ``os.link``-ed to ``run.lock``. ``link`` fails if the name exists, and when it succeeds the
  name appears with its full content, so nobody ever reads a half-written lock. A lock file that
  does not hold a lock record is therefore not "being written": it is damage (or a foreign
  file), and it is reported as such (``LockedError`` naming the file) rather than silently
  taken over; ``pipeline unlock --workdir W --force`` removes it.
* **Removal is serialized.** Every removal (``release``, taking over a stale lock, ``unlock``)
  happens while holding an exclusive ``fcntl.flock`` on a separate ``run.lock.guard`` file, and
  the lock is read again under that guard before it is removed. The only unguarded change is
  creation by ``link``, which cannot replace an existing lock, so under the guard a lock that is
  present stays the very same file until the guard holder removes it: checking "is it stale?"
  and removing it cannot be interleaved with another process taking it over and linking a fresh,
  live lock (without the guard, two processes can both see the same stale lock; one replaces it,
  the other deletes the replacement, and both run). The guard file is never deleted:
  deleting a flock file lets a later process lock a new inode while another holds the old one.
* **Staleness is only judged locally.** A lock whose holder is on this host and whose pid is not
  alive is stale and taken over (``RunLock.taken_over`` keeps its record for the caller's
  message). A lock from another host cannot be checked from here, so it needs
  ``pipeline unlock --force`` from someone who made sure that run is dead; ``unlock`` refuses a
  holder that is alive on this host, with or without ``force``.

The guard relies on ``flock`` working between the processes that share the workdir: always
within one host; across hosts only where the shared filesystem supports it (Linux NFS emulates
``flock`` with byte-range locks). Hard links must be supported by the workdir's filesystem.
"""
from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
import time
import uuid
from pathlib import Path


class LockedError(RuntimeError):
    pass


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:  # a zombie (killed, not yet reaped) holds nothing
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return True


class _Garbage:
    """What a lock file holds when it is not a lock record (kept to name it in messages)."""

    def __init__(self, content: str):
        self.content = content


def _parse(raw: bytes) -> dict | _Garbage:
    """The record in ``raw``, or ``_Garbage``: a record is a JSON object with a positive int pid
    and a str host (``since`` is informational). A non-positive pid is rejected because
    ``os.kill(0 or -1, 0)`` would test a process group, not a holder."""
    try:
        record = json.loads(raw.decode())
    except ValueError:  # JSONDecodeError and UnicodeDecodeError
        return _Garbage(raw[:80].decode(errors="replace"))
    pid = record.get("pid") if isinstance(record, dict) else None
    if (not isinstance(pid, int) or isinstance(pid, bool) or pid <= 0
            or not isinstance(record.get("host"), str)):
        return _Garbage(raw[:80].decode(errors="replace"))
    return record


def _since(record: dict) -> str:
    since = record.get("since")
    return time.ctime(since) if isinstance(since, (int, float)) else "an unknown time"


class RunLock:
    def __init__(self, workdir: Path, run: dict | None = None, name: str = "run.lock"):
        """``run``: what the holder runs, written into the record (JSON values only).
        ``name``: another lock file in ``workdir`` (``pipeline evaluate --out R`` locks
        ``.R.lock`` beside R, since R itself is swapped)."""
        self.run = run
        self.path = Path(workdir) / name
        self.guard_path = self.path.with_name(self.path.name + ".guard")
        self.taken_over: dict | None = None
        self._mine: dict | None = None  # the exact record we linked, so release removes only it

    # -- reading -------------------------------------------------------------------------
    def _read(self) -> dict | _Garbage | None:
        """The current lock: None when there is none. An unreadable file counts as garbage:
        nobody can tell who holds it."""
        try:
            raw = self.path.read_bytes()
        except FileNotFoundError:
            return None
        except OSError as exc:
            return _Garbage(f"<unreadable: {exc}>")
        return _parse(raw)

    def _garbage_error(self, garbage: _Garbage) -> LockedError:
        workdir = self.path.parent
        return LockedError(
            f"{self.path} does not hold a lock record (it holds {garbage.content!r}); locks are "
            f"written whole, so this is no run starting up but a damaged or foreign file: if no run "
            f"is using {workdir}, remove it with `pipeline unlock --workdir {workdir} --force`")

    def holder(self) -> dict | None:
        """Who holds the lock (its record), or None when nobody does. A lock file that holds no
        lock record raises ``LockedError`` with the way out, instead of passing garbage on."""
        held = self._read()
        if isinstance(held, _Garbage):
            raise self._garbage_error(held)
        return held

    def holder_alive(self, record: dict) -> bool | None:
        """Whether the holder of ``record`` runs: None when it is on another host (this host
        cannot tell)."""
        return _alive(record["pid"]) if record["host"] == socket.gethostname() else None

    # -- the guard -----------------------------------------------------------------------
    @contextlib.contextmanager
    def _guarded(self):
        """Exclusive flock on ``run.lock.guard`` for one check-and-remove (see the module doc)."""
        fd = os.open(self.guard_path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            yield
        finally:
            os.close(fd)  # closing drops the flock

    def _link(self, tmp: Path) -> bool:
        try:
            os.link(tmp, self.path)
        except FileExistsError:
            return False
        return True

    # -- taking and giving back ----------------------------------------------------------
    def acquire(self) -> "RunLock":
        """Take the lock, taking over a stale one (``taken_over`` then holds its record).

        Raises ``LockedError`` when a live run on this host holds it, when a run on another host
        holds it (this host cannot tell whether that one is alive), or when the lock file holds
        no lock record."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        me = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.time()}
        if self.run is not None:
            # as it reads back: release compares the record it reads with this one
            me["run"] = json.loads(json.dumps(self.run))
        self.taken_over = None
        tmp = self.path.with_name(f".{self.path.name}.{me['pid']}.{uuid.uuid4().hex}.tmp")
        fd = os.open(tmp, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        try:
            with os.fdopen(fd, "w") as fh:
                json.dump(me, fh)
            if self._link(tmp):  # the common case: no lock there, no guard needed
                self._mine = me
                return self
            with self._guarded():
                # Under the guard a present lock cannot change until we remove it; an absent one
                # can appear (another process's link), hence the loop.
                for _ in range(100):
                    held = self._read()
                    if held is None:
                        if self._link(tmp):
                            self._mine = me
                            return self
                        continue
                    if isinstance(held, _Garbage):
                        raise self._garbage_error(held)
                    if held["host"] != me["host"] or _alive(held["pid"]):
                        raise self._held_error(held, me["host"])
                    os.unlink(self.path)  # stale: its holder is gone
                    self.taken_over = held
                    if self._link(tmp):
                        self._mine = me
                        return self
                    self.taken_over = None  # a fresh run linked first; the loop names it
            raise LockedError(f"could not take {self.path}: it keeps appearing and vanishing")
        finally:
            tmp.unlink(missing_ok=True)  # the lock keeps the inode under its own name

    def _held_error(self, held: dict, host: str) -> LockedError:
        workdir = self.path.parent
        if held["host"] == host:
            return LockedError(
                f"{workdir} is locked by live pid {held['pid']} on this host since {_since(held)}; "
                f"wait for that run or stop it (`pipeline unlock` refuses while it is alive)")
        return LockedError(
            f"{workdir} is locked by pid {held['pid']} on {held['host']} since {_since(held)}, "
            f"which this host cannot check; if that run is dead, run "
            f"`pipeline unlock --workdir {workdir} --force`")

    def release(self) -> None:
        """Remove the lock if it is still the one this object created (same record), so a run
        never removes a lock that someone else holds."""
        if self._mine is None:
            return
        with self._guarded():
            if self._read() == self._mine:
                self.path.unlink(missing_ok=True)
        self._mine = None

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()


def unlock(workdir, force: bool = False) -> dict | None:
    """Remove the lock of a dead run; returns the removed record, or None when not locked.

    A holder alive on this host is refused even with ``force``: removing its lock lets a second
    run interleave with it. A holder on another host cannot be checked from here, so its lock
    (and a lock file holding no lock record, returned as ``{"content": ...}``) is removed only
    with ``force``, by someone who made sure that run is dead. A holder on this host whose pid is
    gone is removed without ``force``."""
    lock = RunLock(Path(workdir))
    if not lock.path.exists():
        return None
    host = socket.gethostname()
    with lock._guarded():
        held = lock._read()
        if held is None:
            return None
        if isinstance(held, _Garbage):
            if not force:
                raise lock._garbage_error(held)
            lock.path.unlink(missing_ok=True)
            return {"content": held.content}
        if held["host"] == host:
            if _alive(held["pid"]):
                raise LockedError(f"{lock.path} is held by live pid {held['pid']} on this host "
                                  f"since {_since(held)}; stop that run first")
        elif not force:
            raise LockedError(
                f"{lock.path} is held by pid {held['pid']} on {held['host']}, which this host "
                f"cannot check; make sure that run is dead, then run "
                f"`pipeline unlock --workdir {workdir} --force`")
        lock.path.unlink(missing_ok=True)
        return held
