"""The DAG runner: plan which items each stage must (re)compute, run them, commit parts.

An item is one input row of a stage. Its key hashes the stage name, code version, params,
key library versions and the input row's ``data_version``. The runner walks the stages in
order: an item whose key is already in the stage's manifest is cached; the rest run on the
executor and their rows are committed in parts as they finish. The stage's current view
is the rows of the current keys, which become the next stage's inputs.
"""
from __future__ import annotations

import json
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc

from manifests.hashing import ItemKeyer
from manifests.store import ManifestStore
from pipeline.config import RunConfig, build_params
from pipeline.executors import make_executor
from pipeline.lock import RunLock
from pipeline.sources import expand_sources, source_table
from pipeline.stage import Stage, Task, params_dict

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


@dataclass
class StageSummary:
    name: str
    ran: int = 0
    cached: int = 0
    statuses: Counter = field(default_factory=Counter)
    reasons: Counter = field(default_factory=Counter)
    errors: Counter = field(default_factory=Counter)
    seconds: float = 0.0

    def line(self) -> str:
        s = self.statuses
        text = (f"{self.name:<16} items: {self.ran} run, {self.cached} cached | rows: "
                f"{s['ok']} ok, {s['dropped']} dropped, {s['failed']} failed | {self.seconds:.1f}s")
        return text


class Pipeline:
    def __init__(self, stages: list[Stage], config: RunConfig):
        self.stages = list(stages)
        self.by_name = {s.name: s for s in self.stages}
        for stage in self.stages:
            if stage.upstream is not None and stage.upstream not in self.by_name:
                raise ValueError(f"stage {stage.name}: unknown upstream {stage.upstream!r}")
        self.config = config
        self.workdir = Path(config.workdir).resolve()
        self._stores: dict[str, ManifestStore] = {}

    # -- pieces --------------------------------------------------------------------------
    def store(self, name: str) -> ManifestStore:
        if name not in self._stores:
            stage = self.by_name[name]
            self._stores[name] = ManifestStore(self.workdir / "manifests" / name, stage.columns)
        return self._stores[name]

    CALIBRATION = "calibration.json"

    def calibrated(self) -> dict[str, dict]:
        """Stage params that `pipeline calibrate` chose for this workdir."""
        path = self.workdir / self.CALIBRATION
        return json.loads(path.read_text()).get("stages", {}) if path.exists() else {}

    def params(self, stage: Stage):
        # calibration replaces defaults; an explicit config or --set value still wins
        overrides = {**self.calibrated().get(stage.name, {}), **self.config.stages.get(stage.name, {})}
        return build_params(stage.Params, overrides, stage.name)

    def keyer(self, stage: Stage) -> ItemKeyer:
        return ItemKeyer(stage.name, stage.code_version, params_dict(self.params(stage)),
                         stage.library_versions())

    def chain(self, until: str | None = None) -> list[Stage]:
        """Stages in dependency order, up to and including ``until``."""
        order, seen = [], set()

        def visit(stage: Stage):
            if stage.name in seen:
                return
            if stage.upstream:
                visit(self.by_name[stage.upstream])
            seen.add(stage.name)
            order.append(stage)

        targets = [self.by_name[until]] if until else self.stages
        if until and until not in self.by_name:
            raise ValueError(f"unknown stage {until!r}; stages: {list(self.by_name)}")
        for stage in targets:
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

    # -- status without running ----------------------------------------------------------
    def plan(self, until: str | None = None, retry_failed: bool = False) -> list[StagePlan]:
        plans, views, waiting = [], {}, False
        for stage in self.chain(until):
            inputs = self.inputs(stage, views)
            plan = self.plan_stage(stage, inputs, retry_failed)
            plan.waiting = waiting
            waiting = waiting or bool(plan.todo)
            views[stage.name] = self.view(stage, plan.keys)
            plans.append(plan)
        return plans

    def current_view(self, name: str) -> pa.Table:
        """The rows of ``name`` for the current config (its items that have run)."""
        views: dict[str, pa.Table] = {}
        for stage in self.chain(name):
            plan = self.plan_stage(stage, self.inputs(stage, views), retry_failed=False)
            views[stage.name] = self.view(stage, plan.keys)
        return views[name]

    # -- what the last run ran ------------------------------------------------------------
    LAST_RUN = "last-run.json"

    def remember(self) -> None:
        """Record sources and params so `status`/`show` without them describe this run."""
        from manifests.store import atomic_write_bytes
        self.workdir.mkdir(parents=True, exist_ok=True)
        doc = {"sources": self.config.sources, "stages": self.config.stages}
        atomic_write_bytes(self.workdir / self.LAST_RUN, json.dumps(doc, indent=1).encode())

    # -- running -------------------------------------------------------------------------
    def run(self, until: str | None = None, only: str | None = None, retry_failed: bool = False,
            progress: bool = True, log=print) -> list[StageSummary]:
        chain = self.chain(only or until)
        with RunLock(self.workdir) as lock:
            if lock.taken_over:
                log(f"note: took over a stale lock of pid {lock.taken_over.get('pid')} "
                    f"on {lock.taken_over.get('host')}")
            for stage in chain:
                removed = self.store(stage.name).recover()
                if removed:
                    log(f"{stage.name}: removed {len(removed)} uncommitted part file(s) of a killed run")
            executor = None
            summaries, views = [], {}
            try:
                for stage in chain:
                    inputs = self.inputs(stage, views)
                    plan = self.plan_stage(stage, inputs, retry_failed)
                    run_it = only is None or stage.name == only
                    summary = StageSummary(stage.name, cached=plan.cached)
                    started = time.perf_counter()
                    if run_it and plan.todo:
                        if executor is None:
                            executor = make_executor(self.config.executor, self.config.workers,
                                                     self.config.scheduler)
                        summary.ran = self._execute(stage, plan, inputs, executor, progress)
                    summary.seconds = time.perf_counter() - started
                    views[stage.name] = self.view(stage, plan.keys)
                    if not run_it:
                        continue
                    view = views[stage.name]
                    stage.finalize(view, plan.params, self.workdir, log=log)
                    summary.statuses.update(view["status"].to_pylist())
                    summary.reasons.update(r for r in view["reason"].to_pylist() if r)
                    summary.errors.update(
                        f"{c}: {m}" for c, m in zip(view["error_class"].to_pylist(),
                                                    view["error_message"].to_pylist()) if c)
                    summaries.append(summary)
                    log(summary.line())
            finally:
                if executor is not None:
                    executor.close()
        return summaries

    def _execute(self, stage: Stage, plan: StagePlan, inputs: pa.Table, executor, progress: bool) -> int:
        store = self.store(stage.name)
        todo_rows = inputs.take(pa.array(plan.todo, pa.int64())).to_pylist()
        tasks = (Task(stage=stage, params=plan.params, item_key=plan.keys[i], input_row=row,
                      workdir=str(self.workdir), max_attempts=self.config.max_attempts,
                      backoff_s=self.config.retry_backoff_s)
                 for i, row in zip(plan.todo, todo_rows))
        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=len(plan.todo), desc=stage.name, unit="item", file=sys.stderr,
                       leave=False, disable=None)
        buffer: list[dict] = []
        buffered_items = 0
        last_flush = time.monotonic()
        count = 0
        for rows in executor.map(tasks):
            buffer.extend(rows)
            buffered_items += 1
            count += 1
            if bar is not None:
                bar.update(1)
            if buffered_items >= self.config.part_items or time.monotonic() - last_flush > 30:
                store.append(buffer)
                buffer, buffered_items, last_flush = [], 0, time.monotonic()
        store.append(buffer)
        if bar is not None:
            bar.close()
        return count
