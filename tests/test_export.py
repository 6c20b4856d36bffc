"""The dataset export and the manifest folders as a user reads them."""
from __future__ import annotations

import os

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import dataset.export as export_module
from dataset.export import export_dataset, export_state
from dataset.schema import FRAME_SCHEMA


class Killed(BaseException):
    """Stands for SIGKILL at one instant: nothing after it runs, no cleanup."""


def normalize_view(workdir, n: int, salt: str) -> pa.Table:
    rows = []
    for k in range(n):
        folder = workdir / "media" / "normalize" / f"{salt}{k}"
        folder.mkdir(parents=True, exist_ok=True)
        frames = pa.table({name: pa.nulls(10, field.type) for name, field in
                           zip(FRAME_SCHEMA.names, FRAME_SCHEMA)}, schema=FRAME_SCHEMA)
        frames = frames.set_column(0, "trajectory_id", pa.array([f"{salt}{k}"] * 10))
        frames = frames.set_column(FRAME_SCHEMA.get_field_index("vx"), "vx", pa.array(np.arange(10.0)))
        pq.write_table(frames, folder / "frames.parquet")
        (folder / "normalized.tum").write_text("# t x y z qx qy qz qw\n")
        rows.append({"status": "ok", "item_key": f"{salt}{k}" * 4, "data_version": salt,
                     "trajectory_id": f"{salt}{k}", "video_id": "v", "clip_id": f"v/{k}",
                     "frames_path": str(folder / "frames.parquet"),
                     "normalized_tum_path": str(folder / "normalized.tum"), "num_images": 0,
                     "num_frames": 10, "trajectory_duration_s": 10 / 15, "fpv": None,
                     "max_speed_ratio": 1.5, "ukf_score": 0.05})
    return pa.Table.from_pylist(rows)


def test_a_kill_at_any_step_of_the_export_leaves_the_old_or_the_new_dataset(tmp_path, monkeypatch):
    old_view = normalize_view(tmp_path, 2, "a")
    export_dataset(old_view, tmp_path, log=lambda *a: None)
    new_view = normalize_view(tmp_path, 3, "b")
    real_replace, real_symlink = os.replace, os.symlink
    for kill_at in range(1, 8):
        calls = 0

        def fatal(fn):
            def wrapper(*args, **kwargs):
                nonlocal calls
                calls += 1
                if calls == kill_at:
                    raise Killed
                return fn(*args, **kwargs)
            return wrapper

        monkeypatch.setattr(export_module.os, "replace", fatal(real_replace))
        monkeypatch.setattr(export_module.os, "symlink", fatal(real_symlink))
        try:
            export_dataset(new_view if kill_at % 2 else old_view, tmp_path, log=lambda *a: None)
        except Killed:
            pass
        monkeypatch.undo()
        assert export_state(tmp_path) is None, f"killed at step {kill_at}"
        trajectories = pq.read_table(tmp_path / "dataset" / "trajectories.parquet").num_rows
        frames = pq.read_table(tmp_path / "dataset" / "frames").num_rows
        assert (trajectories, frames) in ((2, 20), (3, 30)), f"killed at step {kill_at}"
    export_dataset(new_view, tmp_path, log=lambda *a: None)  # and it recovers
    assert pq.read_table(tmp_path / "dataset" / "trajectories.parquet").num_rows == 3


def test_status_reports_a_missing_export(tmp_path):
    assert "no dataset export" in export_state(tmp_path)
    export_dataset(normalize_view(tmp_path, 1, "a"), tmp_path, log=lambda *a: None)
    assert export_state(tmp_path) is None
    os.remove(tmp_path / "dataset")
    assert "no dataset export" in export_state(tmp_path)


def test_the_readme_manifest_snippets_work(tmp_path):
    """README: ``pd.read_parquet("w/manifests/STAGE")`` and ``manifests.store.read``."""
    pd = pytest.importorskip("pandas")
    from manifests.store import read
    from pipeline.config import RunConfig
    from pipeline.runner import Pipeline
    from pipeline.testing import EchoSource, Upper

    config = RunConfig(workdir=str(tmp_path / "w"), sources=["a", "b", "fail:c"], workers=1, part_items=1)
    Pipeline([EchoSource(), Upper()], config).run(progress=False, log=lambda *a: None)
    frame = pd.read_parquet(tmp_path / "w" / "manifests" / "echo")
    assert sorted(frame["value"].dropna()) == ["a", "b"]
    assert len(frame) == 3
    table = read(tmp_path / "w", "upper")
    assert sorted(table["value"].to_pylist()) == ["A", "B"]
