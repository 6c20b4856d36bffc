"""The DAG runner: plan which items each stage must (re)compute, run them, commit parts.

An item is one input row of a stage. Its key hashes the stage name, code version, the
params that shape its output (execution-only ones excluded), key library versions and
the input row's ``data_version``. ``walk`` is the one loop over the stages: inputs (the
upstream's ok rows), the plan (an item whose key is in the stage's manifest is cached),
optionally running the rest, then the stage's current view (the rows of the current
keys), which feeds the next stage. ``plan``, ``current_view`` and ``run`` are that loop
with and without running.
"""
from __future__ import annotations

import json
import os
import shutil
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import pyarrow as pa
import pyarrow.compute as pc

from manifests.hashing import ItemKeyer
from manifests.store import ManifestStore, atomic_write_bytes
from pipeline.config import RunConfig, build_params, key_params, validate_config
from pipeline.executors import make_executor
from pipeline.lock import RunLock
from pipeline.sources import expand_sources, source_table
from pipeline.stage import Stage
from pipeline.worker import Task

SOURCE_COLUMNS = {"source": pa.string()}
"""What the first stage's input rows hold besides the base columns."""


@dataclass
class StagePlan:
    stage: Stage
    params: Any
    keys: list[str] = field(default_factory=list)
    waiting: bool = False
    """Upstream has items still to run, so this stage's inputs are not all known yet."""
    cached: int = 0
    todo: list[int] = field(default_factory=list)
    retry: int = 0
    view: pa.Table | None = None
    """The stage's rows for these keys, once walked."""


@dataclass
class StageSummary:
    name: str
    ran: int = 0
    cached: int = 0
    statuses: Counter = field(default_factory=Counter)
    reasons: Counter = field(default_factory=Counter)
    errors: Counter = field(default_factory=Counter)
    failed_now: int = 0
    """Failed rows among the items this run ran (``--strict``)."""
    seconds: float = 0.0

    def line(self) -> str:
        s = self.statuses
        return (f"{self.name:<16} items: {self.ran} run, {self.cached} cached | rows: "
                f"{s['ok']} ok, {s['dropped']} dropped, {s['failed']} failed | {self.seconds:.1f}s")


class Pipeline:
    CALIBRATION = "calibration.json"
    LAST_RUN = "last-run.json"

    def __init__(self, stages: list[Stage], config: RunConfig, origin: str = "config"):
        self.stages = list(stages)
        self.by_name = {s.name: s for s in self.stages}
        self.config = config
        self.workdir = Path(config.workdir).resolve()
        self.columns: dict[str, dict[str, pa.DataType]] = {}
        self.unversioned: dict[str, frozenset[str]] = {}
        for stage in self.stages:
            self._resolve_columns(stage)
        validate_config(config, list(self.by_name), origin)
        self._params = {s.name: self._build_params(s) for s in self.stages}
        self._stores: dict[str, ManifestStore] = {}

    def _resolve_columns(self, stage: Stage) -> None:
        if stage.name in self.columns:
            return
        up_columns, up_unversioned = SOURCE_COLUMNS, frozenset()
        if stage.upstream is not None:
            upstream = self.by_name.get(stage.upstream)
            if upstream is None:
                raise ValueError(f"stage {stage.name}: unknown upstream {stage.upstream!r}")
            self._resolve_columns(upstream)
            up_columns, up_unversioned = self.columns[upstream.name], self.unversioned[upstream.name]
        missing = [c for c in stage.carry if c not in up_columns]
        if missing:
            raise ValueError(f"stage {stage.name}: carries {missing}, which {stage.upstream or 'the sources'} "
                             f"does not have")
        self.columns[stage.name] = {**{c: up_columns[c] for c in stage.carry}, **stage.columns}
        self.unversioned[stage.name] = frozenset(stage.unversioned) | (frozenset(stage.carry) & up_unversioned)

    # -- pieces --------------------------------------------------------------------------
    def store(self, name: str) -> ManifestStore:
        if name not in self._stores:
            self._stores[name] = ManifestStore(self.workdir / "manifests" / name, self.columns[name])
        return self._stores[name]

    def calibrated(self) -> dict[str, dict]:
        """Stage params that `pipeline calibrate` chose for this workdir."""
        path = self.workdir / self.CALIBRATION
        return json.loads(path.read_text()).get("stages", {}) if path.exists() else {}

    def _build_params(self, stage: Stage):
        # calibration replaces defaults; an explicit config or --set value still wins
        calibrated = self.calibrated().get(stage.name, {})
        explicit = self.config.stages.get(stage.name, {})
        origins = {**{k: str(self.workdir / self.CALIBRATION) for k in calibrated},
                   **self.config.param_origins(stage.name)}
        return build_params(stage.Params, {**calibrated, **explicit}, stage.name, origin=origins)

    def params(self, stage: Stage):
        return self._params[stage.name]

    def keyer(self, stage: Stage) -> ItemKeyer:
        return ItemKeyer(stage.name, stage.code_version, key_params(self.params(stage)),
                         stage.library_versions())

    def chain(self, until: str | None = None) -> list[Stage]:
        """Stages in dependency order, up to and including ``until``."""
        if until and until not in self.by_name:
            raise ValueError(f"unknown stage {until!r}; stages: {list(self.by_name)}")
        order, seen = [], set()

        def visit(stage: Stage):
            if stage.name in seen:
                return
            if stage.upstream:
                visit(self.by_name[stage.upstream])
            seen.add(stage.name)
            order.append(stage)

        for stage in ([self.by_name[until]] if until else self.stages):
            visit(stage)
        return order

    def inputs(self, stage: Stage, views: dict[str, pa.Table]) -> pa.Table:
        if stage.upstream is None:
            return source_table(expand_sources(self.config.sources))
        upstream = views[stage.upstream]
        return upstream.filter(pc.equal(upstream["status"], "ok"))

    def plan_stage(self, stage: Stage, inputs: pa.Table, retry_failed: bool) -> StagePlan:
        plan = StagePlan(stage, self.params(stage))
        keyer = self.keyer(stage)
        plan.keys = [keyer.key(v) for v in inputs["data_version"].to_pylist()]
        table = self.store(stage.name).read()
        done = set(table["item_key"].to_pylist())
        failed = set(pc.filter(table["item_key"], pc.equal(table["status"], "failed")).to_pylist()) \
            if retry_failed else set()
        for index, key in enumerate(plan.keys):
            if key not in done:
                plan.todo.append(index)
            elif key in failed:
                plan.todo.append(index)
                plan.retry += 1
            else:
                plan.cached += 1
        return plan

    def view(self, stage: Stage, keys: list[str]) -> pa.Table:
        return self.store(stage.name).view(keys)

    # -- the one loop ----------------------------------------------------------------------
    def walk(self, until: str | None = None, retry_failed: bool = False,
             visit: Callable[[StagePlan, pa.Table], None] | None = None) -> list[StagePlan]:
        """Plan every stage of the chain; ``visit(plan, inputs)`` may run its items before
        its view is read."""
        plans, views, waiting = [], {}, False
        for stage in self.chain(until):
            inputs = self.inputs(stage, views)
            plan = self.plan_stage(stage, inputs, retry_failed)
            plan.waiting = waiting
            if visit is not None:
                visit(plan, inputs)
            plan.view = views[stage.name] = self.view(stage, plan.keys)
            waiting = waiting or (bool(plan.todo) and visit is None)
            plans.append(plan)
        return plans

    def plan(self, until: str | None = None, retry_failed: bool = False) -> list[StagePlan]:
        return self.walk(until, retry_failed)

    def current_view(self, name: str) -> pa.Table:
        """The rows of ``name`` for the current config (its items that have run)."""
        return self.walk(name)[-1].view

    def remember(self) -> None:
        """Record sources and params so `status`/`show` without them describe this run."""
        self.workdir.mkdir(parents=True, exist_ok=True)
        # cwd: what relative sources are relative to (status may run from elsewhere)
        doc = {"sources": self.config.sources, "stages": self.config.stages, "cwd": os.getcwd()}
        atomic_write_bytes(self.workdir / self.LAST_RUN, json.dumps(doc, indent=1).encode())

    def running_record(self, until: str | None, only: str | None, retry_failed: bool) -> dict:
        """What this run runs, written into its lock record (``RunLock(run=…)``) when it takes
        the lock, so ``pipeline status`` beside the live run can plan the same items: the
        sources as given, the folder they are relative to, the stage params and the stages
        covered. Part of the lock's one atomic creation, and gone with the lock."""
        return {"sources": list(self.config.sources), "cwd": os.getcwd(), "stages": self.config.stages,
                "until": until, "only": only, "retry_failed": retry_failed}

    # -- running -------------------------------------------------------------------------
    def run(self, until: str | None = None, only: str | None = None, retry_failed: bool = False,
            progress: bool = True, log=print) -> list[StageSummary]:
        summaries: list[StageSummary] = []
        executor = None

        def visit(plan: StagePlan, inputs: pa.Table) -> None:
            nonlocal executor
            stage = plan.stage
            if only is not None and stage.name != only:
                return
            summary = StageSummary(stage.name, cached=plan.cached)
            started = time.perf_counter()
            if plan.todo:
                if executor is None:
                    resources = {k: v for s in self.stages for k, v in s.resources.items()}
                    executor = make_executor(self.config.executor, self.config.workers,
                                             self.config.scheduler, self.config.window, resources)
                summary.ran, summary.failed_now = self._execute(plan, inputs, executor, progress)
            summary.seconds = time.perf_counter() - started
            view = self.view(stage, plan.keys)
            stage.finalize(view, plan.params, self.workdir, log=log)
            summary.statuses.update(view["status"].to_pylist())
            summary.reasons.update(r for r in view["reason"].to_pylist() if r)
            summary.errors.update(f"{c}: {m}" for c, m in zip(view["error_class"].to_pylist(),
                                                              view["error_message"].to_pylist()) if c)
            summaries.append(summary)
            log(summary.line())

        with RunLock(self.workdir, run=self.running_record(until, only, retry_failed)) as lock:
            if lock.taken_over:
                log(f"note: took over a stale lock of pid {lock.taken_over.get('pid')} "
                    f"on {lock.taken_over.get('host')}")
            for stage in self.chain(only or until):
                removed = self.store(stage.name).recover()
                if removed:
                    log(f"{stage.name}: removed {len(removed)} uncommitted part file(s) of a killed run")
            self._clear_leftovers()
            try:
                self.walk(only or until, retry_failed, visit)
            finally:
                if executor is not None:
                    executor.close()
        return summaries

    def _clear_leftovers(self) -> None:
        """Scratch and staged folders belong to items in flight; under the lock there are
        none, so what is left is a killed run's (its workers died with it)."""
        shutil.rmtree(self.workdir / "scratch", ignore_errors=True)
        for staging in (self.workdir / "media").glob("*/.staging"):
            shutil.rmtree(staging, ignore_errors=True)

    def _execute(self, plan: StagePlan, inputs: pa.Table, executor, progress: bool) -> tuple[int, int]:
        stage = plan.stage
        store = self.store(stage.name)
        todo_rows = inputs.take(pa.array(plan.todo, pa.int64())).to_pylist()
        columns = tuple(self.columns[stage.name])
        tasks = (Task(stage=stage, params=plan.params, item_key=plan.keys[i], input_row=row,
                      workdir=str(self.workdir), columns=columns,
                      unversioned=self.unversioned[stage.name],
                      max_attempts=self.config.max_attempts, backoff_s=self.config.retry_backoff_s)
                 for i, row in zip(plan.todo, todo_rows))
        bar = StageProgress(stage.name, len(plan.todo)) if progress else None
        buffer: list[dict] = []
        buffered_items = count = failed = 0
        last_flush = time.monotonic()
        for rows in executor.map(tasks):
            buffer.extend(rows)
            failed += sum(r["status"] == "failed" for r in rows)
            buffered_items += 1
            count += 1
            if bar is not None:
                bar.update(failed)
            if (buffered_items >= self.config.part_items
                    or time.monotonic() - last_flush > self.config.flush_interval_s):
                store.append(buffer)
                buffer, buffered_items, last_flush = [], 0, time.monotonic()
        store.append(buffer)
        if bar is not None:
            bar.close()
        return count, failed


class StageProgress:
    """One stage's progress with an estimate of the time left, on stderr.

    On a terminal a tqdm bar (``sfm  40%|████  | 4/10 [00:12<00:18, 3.02s/item, failed=1]``:
    elapsed < left, at the mean rate so far). Elsewhere (a log file, a pipe: tqdm would
    write carriage returns) one plain line after the first item, then at most every
    ``every_s`` seconds, and one at the end."""

    def __init__(self, name: str, total: int, every_s: float = 30.0, file=None):
        self.name, self.total, self.every_s = name, total, every_s
        self.file = file or sys.stderr
        self.done = self.failed = 0
        self.started = self.last_line = time.monotonic()
        self.bar = None
        if self.file.isatty():
            from tqdm import tqdm
            self.bar = tqdm(total=total, desc=name, unit="item", file=self.file, leave=False)

    def update(self, failed: int) -> None:
        """One more item done; ``failed``: the failed rows so far."""
        self.done += 1
        changed, self.failed = failed != self.failed, failed
        if self.bar is not None:
            if changed:
                self.bar.set_postfix(failed=failed, refresh=False)
            self.bar.update(1)
            return
        now = time.monotonic()
        if self.done == 1 or self.done == self.total or now - self.last_line >= self.every_s:
            self.last_line = now
            print(self.line(now - self.started), file=self.file, flush=True)

    def line(self, elapsed: float) -> str:
        left = elapsed / self.done * (self.total - self.done)
        return (f"{self.name}: {self.done}/{self.total} items ({self.failed} failed rows), "
                f"{_clock(elapsed)} elapsed, about {_clock(left)} left")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _clock(seconds: float) -> str:
    seconds = int(round(seconds))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"
