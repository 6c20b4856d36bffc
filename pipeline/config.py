"""Run configuration: a dataclass whose field docstrings are the CLI help (nerfstudio style).

A config file is TOML::

    workdir = "work"
    sources = ["ytsearch20:cinematic drone footage", "clips/my_video.mp4"]
    [stages.shot-split]
    threshold = 27.0

``--set STAGE.FIELD=VALUE`` on the command line overrides the file.
"""
from __future__ import annotations

import ast
import dataclasses
import inspect
import json
import textwrap
import tomllib
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any


@dataclass
class RunConfig:
    workdir: str = "work"
    """Folder that holds all state: manifests, downloaded media, the run lock."""
    sources: list[str] = field(default_factory=list)
    """Inputs of the first stage: URLs, search queries (``ytsearchN:…``), local video files,
    or ``.txt`` files listing one source per line."""
    executor: str = "local"
    """``local`` (joblib/loky processes on this machine) or ``dask``."""
    workers: int = 2
    """Parallel worker processes (local) or LocalCluster workers (dask without --scheduler)."""
    scheduler: str | None = None
    """Address of an existing Dask scheduler, e.g. ``tcp://10.0.0.5:8786``."""
    part_items: int = 1000
    """Items per Parquet part: how much finished work a kill can cost at most."""
    max_attempts: int = 3
    """Attempts for an item whose failure is transient (HTTP 429, bot check, timeouts)."""
    retry_backoff_s: float = 10.0
    """First backoff between transient retries; doubles each attempt."""
    stages: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Per-stage parameter overrides, keyed by stage name."""


@lru_cache(maxsize=None)
def field_docs(cls: type) -> dict[str, str]:
    """The docstring written under each dataclass field, keyed by field name."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError):
        return {}
    body = tree.body[0].body
    docs = {}
    for node, nxt in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def load_config(path: str | Path | None) -> RunConfig:
    if path is None:
        return RunConfig()
    data = tomllib.loads(Path(path).read_text())
    known = {f.name for f in dataclasses.fields(RunConfig)}
    unknown = set(data) - known
    if unknown:
        raise ValueError(f"{path}: unknown config keys {sorted(unknown)}; known: {sorted(known)}")
    return RunConfig(**data)


def parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def apply_overrides(config: RunConfig, assignments: list[str]) -> None:
    for assignment in assignments:
        target, sep, value = assignment.partition("=")
        stage, dot, name = target.partition(".")
        if not sep or not dot:
            raise ValueError(f"--set expects STAGE.FIELD=VALUE, got {assignment!r}")
        config.stages.setdefault(stage, {})[name] = parse_value(value)


def build_params(params_cls: type, overrides: dict[str, Any], stage_name: str):
    fields = {f.name: f for f in dataclasses.fields(params_cls)}
    unknown = set(overrides) - set(fields)
    if unknown:
        raise ValueError(f"stage {stage_name}: unknown params {sorted(unknown)}; "
                         f"known: {sorted(fields)}")
    return params_cls(**overrides)


def params_help(params_cls: type) -> list[str]:
    docs = field_docs(params_cls)
    lines = []
    for f in dataclasses.fields(params_cls):
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        lines.append(f"{f.name} = {default!r}  {docs.get(f.name, '')}".rstrip())
    return lines
