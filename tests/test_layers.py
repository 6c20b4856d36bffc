"""The import graph is one way (docs/ARCHITECTURE.md): a test fails when a layer reaches up.

    app                      the CLI: knows everything
    stages                   one module per stage (``stages/__init__`` is the registry)
    annotator, sim, train    tools and libraries; never a stage module (sim and train use
                             pipeline's lock, config checks and worker helpers)
    quality                  the UKF filter, rules, calibration
    pipeline                 stage contract, runner, executors: only manifests below it
    dataset                  the final manifest: schema, sample builder, image store, export, reader
    poses                    pose maths and readers: numpy / scipy / pyarrow only
    manifests                hashing and storage
Every import counts, also those inside functions.
"""
from __future__ import annotations

import ast
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROJECT = {"app", "stages", "annotator", "sim", "train", "quality", "pipeline", "dataset", "poses", "manifests"}
ALLOWED = {  # package → project packages it may import (besides itself)
    "manifests": set(),
    "poses": set(),
    "dataset": {"manifests", "poses"},
    "pipeline": {"manifests"},
    "quality": {"manifests", "poses", "pipeline"},
    "sim": {"manifests", "poses", "pipeline", "dataset"},
    "train": {"manifests", "poses", "pipeline", "dataset"},
    "annotator": {"manifests", "poses", "quality"},
    "stages": {"manifests", "poses", "pipeline", "quality", "dataset"},
    "app": PROJECT,
}
POSES_THIRD_PARTY = {"numpy", "scipy", "pyarrow"}
POSES_LAZY = {"video.py": {"av"}}  # the one decode helper opens PyAV inside its functions


def imports(path: Path) -> list[tuple[str, int]]:
    tree = ast.parse(path.read_text(), str(path))
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.append((node.module, node.lineno))
    return out


def modules():
    for package in sorted(PROJECT):
        for path in sorted((ROOT / package).rglob("*.py")):
            yield package, path


def test_packages_import_only_the_layers_below_them():
    bad = []
    for package, path in modules():
        for name, line in imports(path):
            top = name.split(".")[0]
            if top in PROJECT and top != package and top not in ALLOWED[package]:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {name}")
    assert not bad, "imports against the layering:\n" + "\n".join(bad)


def test_only_the_registry_and_the_cli_import_stage_modules():
    bad = []
    for package, path in modules():
        if package == "app" or path == ROOT / "stages" / "__init__.py":
            continue
        for name, line in imports(path):
            if name.startswith("stages.") and name != f"stages.{path.stem}":
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {name}")
    assert not bad, "stage modules used as libraries:\n" + "\n".join(bad)


def test_poses_depends_on_numpy_scipy_pyarrow_only():
    stdlib = set(sys.stdlib_module_names)
    bad = []
    for path in sorted((ROOT / "poses").rglob("*.py")):
        allowed = POSES_THIRD_PARTY | POSES_LAZY.get(path.name, set())
        for name, line in imports(path):
            top = name.split(".")[0]
            if top in stdlib or top == "__future__" or top == "poses":
                continue
            if top not in allowed:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {name}")
    assert not bad, "poses/ must stay importable without heavy dependencies:\n" + "\n".join(bad)


def test_the_checks_catch_a_violation(tmp_path):
    """The walker sees imports inside functions too (a check that finds nothing proves nothing)."""
    probe = tmp_path / "probe.py"
    probe.write_text("def f():\n    from stages.sfm import Sfm\n    import pipeline.runner\n")
    assert [n for n, _ in imports(probe)] == ["stages.sfm", "pipeline.runner"]
