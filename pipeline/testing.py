"""Small stages for tests and benchmarks of the runner itself (importable by worker
processes, which a test module is not always)."""
from __future__ import annotations

import os
import time
from dataclasses import dataclass

import pyarrow as pa

from pipeline.stage import Context, Result, Stage, drop, fail, ok


@dataclass
class EchoParams:
    sleep_s: float = 0.0
    """Seconds each item sleeps (to make runs long enough to kill)."""
    salt: str = ""
    """Changes every item key without changing behaviour."""


class EchoSource(Stage):
    """First stage: one row per source. ``drop:…`` sources are dropped, ``fail:…`` fail,
    ``flaky:…`` fail transiently on the first attempt, ``crash:…`` kill their worker."""

    name = "echo"
    Params = EchoParams
    columns = {"value": pa.string(), "pid": pa.int64()}

    def process(self, row: dict, params: EchoParams, ctx: Context) -> Result:
        value = row["source"]
        if params.sleep_s:
            time.sleep(params.sleep_s)
        if value.startswith("crash:"):
            os._exit(13)  # a segfault stand-in: the process dies, no exception
        if value.startswith("drop:"):
            return drop(f"asked to drop {value}", {"value": value})
        if value.startswith("fail:"):
            return fail("ValueError", f"{value}: asked to fail")
        if value.startswith("flaky:") and ctx.attempt == 1:
            return fail("TransientError", f"{value}: first attempt fails", transient=True)
        return ok([{"value": value, "pid": os.getpid()}])


class Upper(Stage):
    name = "upper"
    upstream = "echo"
    columns = {"value": pa.string()}

    def process(self, row: dict, params, ctx: Context) -> Result:
        return ok([{"value": row["value"].upper()}])
