"""Run configuration: a dataclass whose field docstrings are the CLI help (nerfstudio style).

A config file is TOML::

    workdir = "work"
    sources = ["ytsearch20:cinematic drone footage", "clips/my_video.mp4"]
    [stages.shot-split]
    threshold = 27.0

``--set STAGE.FIELD=VALUE`` on the command line overrides the file.

Validation. Stage params are checked against their declared types when the run starts
(``build_params``, with pydantic in strict mode: ``true`` is not a float, ``"high"`` is not
a float, an int is a float; NaN and infinities are never accepted) and against the bounds
a field declares with ``bounded(...)`` / ``execution_only(...)``. The run-level keys and the
stage names are checked by ``validate_config``. Every message starts with where the value
came from: the config file's path, ``--set``, or ``calibration.json``.

Field metadata. ``execution_only(default)`` marks a param that changes how an item is
computed but not what it computes (threads, timeouts, rate limits): ``key_params`` leaves
it out of the item key, so changing it re-uses cached items. ``bounded(default, gt=0)``
declares bounds. Both keep the "docstring under the field" convention of ``field_docs``.
"""
from __future__ import annotations

import ast
import dataclasses
import difflib
import inspect
import json
import math
import textwrap
import tomllib
import typing
from dataclasses import MISSING, dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Callable, Iterable, Literal, Mapping

EXECUTION_ONLY = "execution_only"
"""Field-metadata key: True for a param that does not enter the item key."""
BOUNDS = "bounds"
"""Field-metadata key: ``{"gt": 0, ...}``, the bounds a param's value must respect."""
BOUND_KEYS = ("gt", "ge", "lt", "le")
_BOUND_TEXT = {"gt": ">", "ge": ">=", "lt": "<", "le": "<="}

DEFAULT_ORIGIN = "--set/config"
"""Origin named in a message when the caller does not say where a value came from."""
SET_ORIGIN = "--set"
"""Origin that ``apply_overrides`` records for a ``--set`` value."""


# -- field metadata ---------------------------------------------------------------------
def _bounds(gt=None, ge=None, lt=None, le=None) -> dict[str, Any]:
    bounds = {k: v for k, v in (("gt", gt), ("ge", ge), ("lt", lt), ("le", le)) if v is not None}
    for key, value in bounds.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise TypeError(f"bound {key}={value!r} must be a finite number")
    return bounds


def _field(default, default_factory, metadata: dict[str, Any]):
    if default is not MISSING and default_factory is not MISSING:
        raise TypeError("give default or default_factory, not both")
    return field(default=default, default_factory=default_factory, metadata=metadata)


def bounded(default: Any = MISSING, gt: float | None = None, ge: float | None = None,
            lt: float | None = None, le: float | None = None, *,
            default_factory: Callable[[], Any] | Any = MISSING):
    """A dataclass field whose value must respect the given bounds, e.g.
    ``threshold: float = bounded(27.0, gt=0)``. The docstring below it still documents it."""
    return _field(default, default_factory, {BOUNDS: _bounds(gt, ge, lt, le)})


def execution_only(default: Any = MISSING, *, default_factory: Callable[[], Any] | Any = MISSING,
                   **bounds: float):
    """A dataclass field that changes how an item is computed, not its result (threads,
    timeouts, rate limits): ``key_params`` leaves it out of the item key. Bounds as in
    ``bounded``: ``threads: int = execution_only(1, ge=1)``."""
    unknown = set(bounds) - set(BOUND_KEYS)
    if unknown:
        raise TypeError(f"execution_only: unknown bounds {sorted(unknown)}; known: {list(BOUND_KEYS)}")
    return _field(default, default_factory, {EXECUTION_ONLY: True, BOUNDS: _bounds(**bounds)})


def is_execution_only(f: dataclasses.Field) -> bool:
    return bool(f.metadata.get(EXECUTION_ONLY, False))


def field_bounds(f: dataclasses.Field) -> dict[str, Any]:
    return dict(f.metadata.get(BOUNDS) or {})


def bounds_text(bounds: Mapping[str, Any]) -> str:
    """``{"gt": 0, "le": 1}`` → ``"> 0, <= 1"``."""
    return ", ".join(f"{_BOUND_TEXT[k]} {bounds[k]}" for k in BOUND_KEYS if k in bounds)


def execution_only_fields(params_cls: type) -> list[str]:
    return [f.name for f in dataclasses.fields(params_cls) if is_execution_only(f)]


def key_params(params: Any) -> dict:
    """The params that enter an item key: ``dataclasses.asdict`` minus the fields marked
    ``execution_only``. A mapping is taken as it is."""
    if dataclasses.is_dataclass(params) and not isinstance(params, type):
        skip = set(execution_only_fields(type(params)))
        return {k: v for k, v in dataclasses.asdict(params).items() if k not in skip}
    return dict(params)


# -- the run config ---------------------------------------------------------------------
@dataclass
class RunConfig:
    workdir: str = "work"
    """Folder that holds all state: manifests, downloaded media, the run lock."""
    sources: list[str] = field(default_factory=list)
    """Inputs of the first stage: URLs, search queries (``ytsearchN:…``), local video files,
    or ``.txt`` files listing one source per line."""
    executor: Literal["local", "dask"] = "local"
    """``local`` (joblib/loky processes on this machine) or ``dask``."""
    workers: int = bounded(2, ge=1)
    """Parallel worker processes (local) or LocalCluster workers (dask without --scheduler)."""
    scheduler: str | None = None
    """Address of an existing Dask scheduler, e.g. ``tcp://10.0.0.5:8786``."""
    part_items: int = bounded(1000, ge=1)
    """Items per Parquet part: how much finished work a kill can cost at most."""
    max_attempts: int = bounded(3, ge=1)
    """Attempts for an item whose failure is transient (HTTP 429, bot check, timeouts)."""
    retry_backoff_s: float = bounded(10.0, ge=0)
    """First backoff between transient retries; doubles each attempt."""
    flush_interval_s: float = bounded(30.0, gt=0)
    """Commit finished rows at least this often (seconds): what a kill can cost at most
    besides ``part_items``."""
    window: int = bounded(2, ge=1)
    """Tasks in flight per worker: enough to keep workers busy, few enough that a crash
    names few suspects."""
    stages: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Per-stage parameter overrides, keyed by stage name."""
    origins: dict[str, str] = field(default_factory=dict, init=False, repr=False, compare=False)
    """Where each value came from, for messages: keys are TOML paths (``workers``,
    ``stages.shot-split``, ``stages.shot-split.threshold``), values the config file's path
    or ``--set``. Filled by ``load_config`` and ``apply_overrides``; not part of any key."""

    def param_origins(self, stage: str) -> dict[str, str]:
        """``{field: origin}`` of the stage's params set in the config file or by ``--set``:
        pass it as ``build_params(..., origin=...)``."""
        prefix = f"stages.{stage}."
        return {k[len(prefix):]: v for k, v in self.origins.items() if k.startswith(prefix)}

    @property
    def origin(self) -> str | None:
        """All the places stage params came from, e.g. ``run.toml`` or ``run.toml, --set``
        (None when none was recorded). ``param_origins`` says it per field."""
        places = dict.fromkeys(v for k, v in self.origins.items() if k.startswith("stages."))
        return ", ".join(places) or None


def config_fields() -> list[dataclasses.Field]:
    """The fields a config file may set."""
    return [f for f in dataclasses.fields(RunConfig) if f.init]


@lru_cache(maxsize=None)
def field_docs(cls: type) -> dict[str, str]:
    """The docstring written under each dataclass field, keyed by field name (a base
    class's fields included). The default may be anything, a call included
    (``x: float = bounded(1.0, gt=0)``)."""
    docs: dict[str, str] = {}
    for base in reversed(cls.__mro__[1:]):
        if dataclasses.is_dataclass(base):
            docs.update(field_docs(base))
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError, SyntaxError):
        return docs
    body = tree.body[0].body
    for node, nxt in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def load_config(path: str | Path | None) -> RunConfig:
    """Read a TOML config. Raises ``FileNotFoundError`` for a missing file and ``ValueError``
    (message starting with the path) for bad TOML, unknown keys, or values of the wrong
    type or out of bounds (``validate_config`` without stage names)."""
    if path is None:
        return RunConfig()
    origin = str(path)
    try:
        data = tomllib.loads(Path(path).read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{origin}: not valid TOML: {exc}") from None
    known = {f.name for f in config_fields()}
    unknown = set(data) - known
    if unknown:
        raise ValueError(f"{origin}: unknown config keys {sorted(unknown)}; known: {sorted(known)}")
    config = RunConfig(**data)
    for key, value in data.items():
        config.origins[key] = origin
        if key == "stages" and isinstance(value, dict):
            for stage, params in value.items():
                config.origins[f"stages.{stage}"] = origin
                if isinstance(params, dict):
                    for name in params:
                        config.origins[f"stages.{stage}.{name}"] = origin
    validate_config(config, None, origin)
    return config


def parse_value(text: str) -> Any:
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def apply_overrides(config: RunConfig, assignments: list[str], origin: str = SET_ORIGIN) -> None:
    """Apply ``STAGE.FIELD=VALUE`` assignments (VALUE is JSON, else a string) and record
    ``origin`` for each in ``config.origins``. Raises ``ValueError`` for a malformed one;
    the stage name and the value are checked by ``validate_config`` / ``build_params``."""
    for assignment in assignments:
        target, sep, value = assignment.partition("=")
        stage, dot, name = target.partition(".")
        if not sep or not dot or not stage or not name:
            raise ValueError(f"--set expects STAGE.FIELD=VALUE, got {assignment!r}")
        params = config.stages.setdefault(stage, {})
        if not isinstance(params, dict):
            raise ValueError(f"{origin}: [stages.{stage}] is not a table of params")
        params[name] = parse_value(value)
        config.origins.setdefault(f"stages.{stage}", origin)
        config.origins[f"stages.{stage}.{name}"] = origin


# -- validation -------------------------------------------------------------------------
def _type_text(tp: Any) -> str:
    if isinstance(tp, type) and not typing.get_args(tp):
        return tp.__name__
    return str(tp).replace("typing.", "")


@lru_cache(maxsize=None)
def _field_checks(cls: type) -> dict[str, tuple[Any, str, Any]]:
    """Per init field of a dataclass: (pydantic TypeAdapter, expected-value text, type)."""
    from pydantic import ConfigDict, Field, TypeAdapter

    try:  # stage modules use ``from __future__ import annotations``: resolve the strings
        hints = typing.get_type_hints(cls, include_extras=True)
    except Exception:  # noqa: BLE001 - an unresolvable hint: check what can be checked
        hints = {f.name: f.type for f in dataclasses.fields(cls) if not isinstance(f.type, str)}
    config = ConfigDict(strict=True, allow_inf_nan=False, arbitrary_types_allowed=True)
    checks = {}
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        tp = hints.get(f.name, Any)
        bounds = field_bounds(f)
        expected = _type_text(tp) + (f" {bounds_text(bounds)}" if bounds else "")
        annotated = typing.Annotated[tp, Field(**bounds)] if bounds else tp
        try:
            adapter = TypeAdapter(annotated, config=config)
        except Exception:  # noqa: BLE001 - a type that carries its own pydantic config
            adapter = TypeAdapter(annotated)
        checks[f.name] = (adapter, expected, tp)
    return checks


def _check_fields(cls: type, values: Mapping[str, Any], origin_of: Callable[[str], str],
                  where: str) -> tuple[dict[str, Any], list[str]]:
    """Validate ``values`` (field → value) against ``cls``'s field types and bounds. Returns
    the validated values (an int given for a float is a float) and the error messages."""
    from pydantic import ValidationError

    checks = _field_checks(cls)
    out, errors = {}, []
    for name, value in values.items():
        adapter, expected, tp = checks[name]
        if isinstance(value, list) and (tp is tuple or typing.get_origin(tp) is tuple):
            value = tuple(value)  # TOML and JSON have arrays, not tuples
        try:
            out[name] = adapter.validate_python(value)
        except ValidationError as exc:
            for err in exc.errors(include_url=False):
                loc = ".".join(str(part) for part in (name, *err.get("loc", ())))
                errors.append(f"{origin_of(name)}: {where}{loc}: {err['msg']} "
                              f"(got {err.get('input', value)!r}; expected {expected})")
    return out, errors


check_fields = _check_fields  # for other config dataclasses (training's) to use the same rules


def _origin_lookup(origin: str | Mapping[str, str] | None) -> Callable[[str], str]:
    if origin is None:
        return lambda name: DEFAULT_ORIGIN
    if isinstance(origin, str):
        return lambda name: origin
    return lambda name: origin.get(name, DEFAULT_ORIGIN)


def build_params(params_cls: type, overrides: Mapping[str, Any] | None, stage_name: str,
                 origin: str | Mapping[str, str] | None = DEFAULT_ORIGIN):
    """An instance of the ``params_cls`` dataclass with ``overrides`` applied, each checked
    against the field's declared type (strict: no bool or string for a number, int is fine
    for a float, no NaN/±inf) and bounds. ``origin`` says where the values came from: one
    text (a config file's path, ``--set``) or ``{field: text}`` (``config.param_origins``).

    Raises ``ValueError``: unknown fields (``... unknown params ['x']; known: [...]``) or
    one line per bad value joined by ``; ``, e.g. ``run.toml: [stages.ukf-threshold]
    threshold: Input should be a finite number (got nan; expected float > 0)``."""
    origin_of = _origin_lookup(origin)
    if overrides is None:
        overrides = {}
    if not isinstance(overrides, Mapping):
        raise ValueError(f"{origin_of('')}: [stages.{stage_name}] must be a table of params, "
                         f"got {overrides!r}")
    known = list(_field_checks(params_cls))
    unknown = set(overrides) - set(known)
    if unknown:
        places = ", ".join(dict.fromkeys(origin_of(k) for k in sorted(unknown)))
        raise ValueError(f"{places}: stage {stage_name}: unknown params {sorted(unknown)}; "
                         f"known: {sorted(known)}")
    values, errors = _check_fields(params_cls, overrides, origin_of, f"[stages.{stage_name}] ")
    if errors:
        raise ValueError("; ".join(errors))
    return params_cls(**values)


def check_arguments(args_cls: type, values: Mapping[str, Any]):
    """Command-line arguments (``{field: value}``, None meaning "not given") checked against
    the ``args_cls`` dataclass's types and bounds with the same strict rules as stage params:
    one line per bad value, naming the flag (``--seconds: Input should be a finite number
    (got inf; expected float > 0, <= 3600)``). Returns the dataclass instance."""
    given = {k: v for k, v in values.items() if v is not None}
    checked, errors = _check_fields(args_cls, given, lambda name: "--" + name.replace("_", "-"), "")
    if errors:
        raise ValueError("; ".join(e.split(": ", 1)[0] + ": " + e.split(": ", 1)[1].split(": ", 1)[-1]
                                   for e in errors))
    return args_cls(**checked)


def validate_config(config: RunConfig, stage_names: Iterable[Any] | None = None,
                    origin: str | None = None) -> None:
    """Check a run config; raise ``ValueError`` naming where each bad value came from
    (``config.origins``, else ``origin``, else ``config``).

    Always: ``sources`` is a list of strings (a bare string is refused: write
    ``sources = ["x.mp4"]``), every run-level key has its declared type and bounds
    (``workers`` ≥ 1, ``executor`` local|dask, ``part_items`` ≥ 1, ``max_attempts`` ≥ 1,
    ``retry_backoff_s`` ≥ 0) and ``stages`` is a table of tables. With ``stage_names``
    (names, or Stage objects with ``.name``/``.Params``), a stage name in ``config.stages``
    that is not one of them is an error listing the known ones; for Stage objects each
    stage's params are also checked with ``build_params``."""
    fallback = origin or "config"

    def origin_of(key: str) -> str:
        return config.origins.get(key, fallback)

    if isinstance(config.sources, str):
        raise ValueError(f"{origin_of('sources')}: sources must be a list of strings, not one "
                         f"string: write sources = [{json.dumps(config.sources)}]")
    values = {f.name: getattr(config, f.name) for f in config_fields()}
    _, errors = _check_fields(RunConfig, values, origin_of, "")
    if errors:
        raise ValueError("; ".join(errors))
    if stage_names is None:
        return
    stages = list(stage_names)
    names = [s if isinstance(s, str) else s.name for s in stages]
    errors = []
    for name in config.stages:
        if name not in names:
            close = difflib.get_close_matches(name, names, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            errors.append(f"{origin_of(f'stages.{name}')}: unknown stage [stages.{name}]{hint}; "
                          f"known stages: {', '.join(names)}")
    if errors:
        raise ValueError("; ".join(errors))
    for stage in stages:
        if not isinstance(stage, str) and getattr(stage, "Params", None) is not None:
            overrides = config.stages.get(stage.name, {})
            build_params(stage.Params, overrides, stage.name,
                         origin={k: origin_of(f"stages.{stage.name}.{k}") for k in overrides})


def params_help(params_cls: type) -> list[str]:
    """One line per param: ``name = default  doc [bounds] [execution only: ...]``."""
    docs = field_docs(params_cls)
    lines = []
    for f in dataclasses.fields(params_cls):
        if not f.init:
            continue
        default = f.default if f.default is not MISSING else (
            f.default_factory() if f.default_factory is not MISSING else None)
        marks = []
        bounds = field_bounds(f)
        if bounds:
            marks.append(f"[must be {bounds_text(bounds)}]")
        if is_execution_only(f):
            marks.append("[execution only: not in the cache key]")
        lines.append(" ".join([f"{f.name} = {default!r}  {docs.get(f.name, '')}".rstrip(), *marks]))
    return lines
