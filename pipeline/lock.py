"""One run per workdir. The lock file says who holds it (pid, host, since when).

A lock left by a process that is gone (same host, pid not alive) is stale and taken over
with a message; a lock from another host cannot be checked from here, so it needs
``pipeline unlock``.
"""
from __future__ import annotations

import json
import os
import socket
import time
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


class RunLock:
    def __init__(self, workdir: Path):
        self.path = Path(workdir) / "run.lock"
        self.taken_over: dict | None = None

    def holder(self) -> dict | None:
        try:
            return json.loads(self.path.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return None

    def acquire(self) -> "RunLock":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        me = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.time()}
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                held = self.holder()
                if held is None or (held.get("host") == me["host"] and not _alive(int(held["pid"]))):
                    self.taken_over = held
                    self.path.unlink(missing_ok=True)
                    continue
                raise LockedError(
                    f"{self.path.parent} is locked by pid {held.get('pid')} on {held.get('host')} "
                    f"since {time.ctime(held.get('since', 0))}; if that run is dead, run "
                    f"`pipeline unlock --workdir {self.path.parent}`") from None
            with os.fdopen(fd, "w") as fh:
                json.dump(me, fh)
            return self
        raise LockedError(f"could not take {self.path}")

    def release(self) -> None:
        held = self.holder()
        if held and held.get("pid") == os.getpid():
            self.path.unlink(missing_ok=True)

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()
