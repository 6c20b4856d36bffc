"""The dask executor on a real LocalCluster bound to 127.0.0.1."""
import dask

from manifests.schema import VOLATILE_COLUMNS
from pipeline.config import RunConfig
from pipeline.runner import Pipeline
from pipeline.testing import EchoSource, Upper
from stages import default_stages


def stable(table):
    rows = [{k: v for k, v in r.items() if k not in VOLATILE_COLUMNS} for r in table.to_pylist()]
    return sorted(rows, key=lambda r: r["row_id"])


def test_dask_executor_gives_the_same_manifest_as_local(tmp_path, local_videos, tiny_site):
    sources = local_videos(2) + [str(tiny_site / "two-shots.mp4"), str(tiny_site / "broken.mp4")]
    views = {}
    for executor in ("local", "dask"):
        config = RunConfig(workdir=str(tmp_path / executor), sources=sources, executor=executor,
                           workers=2)
        pipe = Pipeline(default_stages(), config)
        summaries = pipe.run(until="caption-filter", progress=False, log=lambda *a: None)
        assert [s.ran for s in summaries] == [4, 3, 12]  # 5 clips per testvideo, 2 for two-shots
        views[executor] = {s.name: stable(pipe.current_view(s.name)) for s in summaries}
    for stage in ("scrape", "shot-split", "caption-filter"):
        assert views["dask"][stage] == views["local"][stage], stage
    statuses = [r["status"] for r in views["dask"]["caption-filter"]]
    assert "dropped" in statuses and "ok" in statuses  # the spoken line drops a clip


def test_a_task_that_kills_its_dask_worker_becomes_a_crashed_row(tmp_path):
    config = RunConfig(workdir=str(tmp_path / "w"), sources=["a", "crash:x", "b"], executor="dask",
                       workers=2)
    pipe = Pipeline([EchoSource(), Upper()], config)
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        [echo, upper] = pipe.run(progress=False, log=lambda *a: None)
    assert echo.statuses == {"ok": 2, "failed": 1}
    [crashed] = [r for r in pipe.current_view("echo").to_pylist() if r["status"] == "failed"]
    assert crashed["error_class"] == "crashed" and "worker" in crashed["error_message"]
    assert upper.ran == 2



def test_sfm_runs_on_dask_workers_holding_one_sfm_slot_each(tmp_path, flight):
    from pipeline.executors import DaskExecutor

    wanted = {k: v for stage in default_stages() for k, v in stage.resources.items()}
    assert wanted == {"sfm": 1}  # the LocalCluster offers what the stages declare
    executor = DaskExecutor(workers=2, resources=wanted)
    try:
        offered = [w["resources"] for w in executor.client.scheduler_info()["workers"].values()]
        assert offered == [{"sfm": 1}, {"sfm": 1}]
        assert executor._resources_for({"gpu": 1}) is None  # offered by none: not waited for
    finally:
        executor.close()
    video, _ = flight
    config = RunConfig(workdir=str(tmp_path / "w"), sources=[str(video)], executor="dask", workers=2,
                       stages={"sfm": {"threads": 1}})
    pipe = Pipeline(default_stages(), config)
    summaries = pipe.run(until="sfm", progress=False, log=lambda *a: None)
    assert summaries[-1].name == "sfm" and summaries[-1].ran == 1
    [row] = pipe.current_view("sfm").to_pylist()
    assert row["status"] == "ok" and row["registered"] == row["reconstructed"]
