"""Kill -9 in the middle of shot-split, resume, and compare with an uninterrupted run."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from manifests.schema import VOLATILE_COLUMNS
from pipeline.config import RunConfig
from pipeline.runner import Pipeline
from stages import default_stages

ROOT = Path(__file__).resolve().parents[1]


def cli(*args, workdir, config):
    # up to caption-filter: the resume mechanics under test are the same for every stage,
    # and SfM on five 24-second clips would take minutes (test_sfm covers that stage)
    return [sys.executable, "-m", "pipeline.cli", *args, "--until", "caption-filter",
            "--workdir", str(workdir), "--config", str(config)]


def write_config(path: Path, sources, part_items=1):
    path.write_text(f"sources = {json.dumps(sources)}\nworkers = 1\npart_items = {part_items}\n")
    return path


def manifest(workdir, sources, stage):
    pipe = Pipeline(default_stages(), RunConfig(workdir=str(workdir), sources=sources))
    rows = pipe.current_view(stage).to_pylist()
    return sorted(({k: v for k, v in r.items() if k not in VOLATILE_COLUMNS} for r in rows),
                  key=lambda r: r["row_id"]), pipe


def test_kill_9_during_shot_split_then_resume_matches_an_uninterrupted_run(tmp_path, local_videos):
    sources = local_videos(5)
    config = write_config(tmp_path / "cfg.toml", sources)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}

    reference = tmp_path / "reference"
    subprocess.run(cli("run", "--no-progress", workdir=reference, config=config), check=True,
                   env=env, cwd=ROOT, capture_output=True)

    killed = tmp_path / "killed"
    proc = subprocess.Popen(cli("run", "--no-progress", workdir=killed, config=config), env=env,
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    parts = killed / "manifests" / "shot-split"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if parts.exists() and len(list(parts.glob("*.commit"))) >= 2:
            break
        time.sleep(0.02)
    assert proc.poll() is None, "the run ended before it could be killed"
    time.sleep(0.3)  # land somewhere inside the next item
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done_before = len(list(parts.glob("*.commit")))
    assert 2 <= done_before < 5, "kill did not land in the middle of shot-split"
    assert (killed / "run.lock").exists()  # the dead run's lock is left behind

    resumed = subprocess.run(cli("run", "--no-progress", workdir=killed, config=config), env=env,
                             cwd=ROOT, capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr
    assert "stale lock" in resumed.stdout
    assert f"shot-split       items: {5 - done_before} run, {done_before} cached" in resumed.stdout

    for stage in ("scrape", "shot-split", "caption-filter"):
        got, pipe = manifest(killed, sources, stage)
        want, _ = manifest(reference, sources, stage)
        assert got == want, stage
        assert len({r["row_id"] for r in got}) == len(got)  # no duplicated rows
    # each shot-split item was committed exactly once: nothing finished was recomputed
    import pyarrow.parquet as pq
    committed = [p.with_suffix(".parquet") for p in parts.glob("*.commit")]
    keys = [k for p in committed for k in set(pq.read_table(p, columns=["item_key"])["item_key"].to_pylist())]
    assert len(keys) == len(set(keys)) == 5

    again = subprocess.run(cli("run", "--no-progress", workdir=killed, config=config), env=env,
                           cwd=ROOT, capture_output=True, text=True, check=True)
    for line in again.stdout.splitlines():
        if "items:" in line:
            assert " 0 run," in line, line


def test_changing_a_shot_split_param_reruns_it_and_only_new_clips_downstream(tmp_path, local_videos):
    sources = local_videos(1)
    config = write_config(tmp_path / "cfg.toml", sources, part_items=50)
    workdir = tmp_path / "w"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    subprocess.run(cli("run", "--no-progress", workdir=workdir, config=config), env=env, cwd=ROOT,
                   check=True, capture_output=True)
    before, _ = manifest(workdir, sources, "caption-filter")
    out = subprocess.run(cli("run", "--no-progress", "--set", "shot-split.max_clip_s=5", workdir=workdir,
                             config=config), env=env, cwd=ROOT, check=True, capture_output=True,
                         text=True).stdout
    lines = {ln.split()[0]: ln for ln in out.splitlines() if "items:" in ln}
    assert "items: 0 run, 1 cached" in lines["scrape"]
    assert "items: 1 run, 0 cached" in lines["shot-split"]
    pipe = Pipeline(default_stages(), RunConfig(workdir=str(workdir), sources=sources,
                                                stages={"shot-split": {"max_clip_s": 5}}))
    clips = pipe.current_view("shot-split").to_pylist()
    assert all(c["duration_s"] <= 5 for c in clips if c["status"] == "ok")
    unchanged = {(c["start_s"], c["end_s"]) for c in clips} & {(c["start_s"], c["end_s"]) for c in before}
    ran_downstream = int(lines["caption-filter"].split("items: ")[1].split()[0])
    assert ran_downstream == len([c for c in clips if c["status"] == "ok"]) - len(unchanged)
    assert unchanged, "the first shot (1 s) is the same clip under both params"
