"""The cache never points at files another item overwrote, and only what shapes a result
enters its key (issue: trustworthy cache). One rendered flight through every stage, then
params changed and changed back."""
from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from pipeline.config import RunConfig
from pipeline.runner import Pipeline
from stages import default_stages

QUIET = {"progress": False, "log": lambda *a: None}


def run(workdir: Path, video: Path, **stages) -> tuple[Pipeline, dict]:
    config = RunConfig(workdir=str(workdir), sources=[str(video)], workers=1,
                       stages={"sfm": {"threads": 1}, **stages})
    pipe = Pipeline(default_stages(), config)
    ran = {s.name: s.ran for s in pipe.run(**QUIET)}
    return pipe, ran


def export_matches_rows(pipe: Pipeline) -> None:
    """trajectories.parquet, frames/ and the normalize rows tell the same story."""
    root = pipe.workdir / "dataset"
    [traj] = pq.read_table(root / "trajectories.parquet").to_pylist()
    frames = pq.read_table(root / "frames").to_pylist()
    assert traj["num_images"] == sum(1 for f in frames if f["image_path"])
    assert traj["num_frames"] == len(frames)
    [row] = pipe.current_view("normalize").to_pylist()
    items = json.loads((root / "items.json").read_text())["normalize_items"]
    assert [k for k, _ in items] == [row["item_key"]]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory, flight):
    video, _ = flight
    workdir = tmp_path_factory.mktemp("cache") / "w"
    run(workdir, video)
    return workdir, video


def test_changing_sfm_fps_and_back_keeps_every_row_pointing_at_its_own_files(workdir):
    workdir, video = workdir
    run(workdir, video, sfm={"threads": 1, "fps": 10.0})
    pipe, ran = run(workdir, video)  # back to 15 fps: everything cached
    assert ran["sfm"] == ran["normalize"] == 0
    [sfm] = pipe.current_view("sfm").to_pylist()
    table = pq.read_table(sfm["trajectory_path"])
    assert table.num_rows == sfm["frames"] == 45  # not the 10-fps run's 30 frames
    assert Path(sfm["trajectory_path"]).parent.name == sfm["item_key"]
    export_matches_rows(pipe)


def test_normalize_image_fps_and_jpeg_quality_round_trips_rebuild_the_export(workdir):
    workdir, video = workdir
    pipe, _ = run(workdir, video)
    before = (pipe.workdir / "dataset" / "VERSION").read_text()
    run(workdir, video, normalize={"image_fps": 5})
    pipe, ran = run(workdir, video)
    assert ran["normalize"] == 0
    export_matches_rows(pipe)
    assert (pipe.workdir / "dataset" / "VERSION").read_text() == before
    pipe, _ = run(workdir, video, normalize={"jpeg_quality": 60})
    assert (pipe.workdir / "dataset" / "VERSION").read_text() != before  # rebuilt
    frames = pq.read_table(pipe.workdir / "dataset" / "frames").to_pylist()
    [row] = pipe.current_view("normalize").to_pylist()
    assert frames == pq.read_table(row["frames_path"]).to_pylist()
    export_matches_rows(pipe)


def test_execution_only_params_leave_the_cache_alone(workdir):
    workdir, video = workdir
    pipe, ran = run(workdir, video, sfm={"threads": 2, "timeout_s": 900.0, "keep_scratch": True},
                    **{"shot-split": {"decode_threads": 2}, "scrape": {"socket_timeout_s": 5.0},
                       "ukf-score": {"engine": "filterpy"}})
    assert set(ran.values()) == {0}, ran


def test_an_upstream_rerun_with_the_same_result_leaves_downstream_cached(workdir):
    """min_registered changes sfm's key, not its result (every frame registers): the new
    rows differ only in paths and timings, which do not enter data_version."""
    workdir, video = workdir
    pipe, ran = run(workdir, video, sfm={"threads": 1, "min_registered": 0.4})
    assert ran["sfm"] == 1
    assert ran["ukf-score"] == ran["ukf-threshold"] == ran["normalize"] == 0
