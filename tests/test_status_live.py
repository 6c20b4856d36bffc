"""`pipeline status` beside a live `pipeline run` (issue 22): it names the running run's
sources and counts what that run's committed manifest parts hold so far, without writing
anything; and the run's progress lines carry an estimate of the time left.

The run is a real subprocess on real video (three copies of the shared test video and a
missing file, up to caption-filter, one item per part). It is paused with SIGSTOP once
shot-split has committed a part, so the moment status looks at is known; its lock is
held and its pid alive all along, as in any run."""
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def tree(workdir: Path) -> dict:
    """What the run's parent writes (the top level and the manifests; workers write only
    scratch and media): name → (size, mtime)."""
    paths = [*workdir.iterdir(), *(workdir / "manifests").rglob("*")]
    return {str(p.relative_to(workdir)): (p.stat().st_size, p.stat().st_mtime_ns) for p in paths}


def status(workdir: Path) -> str:
    done = subprocess.run([sys.executable, "-m", "app.cli", "status", "--workdir", str(workdir)], cwd=ROOT,
                          env={**os.environ, "PYTHONPATH": str(ROOT)}, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return done.stdout


def test_status_during_a_run_shows_its_sources_and_committed_counts(tmp_path, local_videos):
    local_videos(3)  # tmp_path/videos/clip{0,1,2}.mp4
    (tmp_path / "cfg.toml").write_text('sources = ["videos", "videos/gone.mp4"]\nworkers = 1\npart_items = 1\n')
    workdir = tmp_path / "w"
    err = tmp_path / "run.err"
    with open(err, "w") as fh:  # relative sources, from tmp_path; status runs from ROOT
        run = subprocess.Popen([sys.executable, "-m", "app.cli", "run", "--until", "caption-filter",
                                "--workdir", "w", "--config", "cfg.toml"], cwd=tmp_path, stdout=subprocess.PIPE,
                               stderr=fh, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        parts = workdir / "manifests" / "shot-split"
        deadline = time.monotonic() + 120
        while run.poll() is None and time.monotonic() < deadline:
            if parts.exists() and any(parts.glob("_*.commit")):
                break
            time.sleep(0.02)
        assert run.poll() is None, "the run ended before shot-split committed a part"
        run.send_signal(signal.SIGSTOP)
        committed = len(list(parts.glob("_*.commit")))  # one item per part
        assert 1 <= committed < 3

        before = tree(workdir)
        out = status(workdir)
        assert tree(workdir) == before  # read-only: no file of the run's touched, none added

        assert f"locked by pid {run.pid} on " in out and "(running)" in out
        assert f"pipeline run (up to caption-filter) in {tmp_path}" in out
        assert "sources (2): videos, videos/gone.mp4" in out
        assert "scrape           items: 4 done, 4 cached, 0 to do | rows: 3 ok, 0 dropped, 1 failed" in out
        assert "failed 1: FileNotFoundError: videos/gone.mp4: no such file or folder" in out
        assert (f"shot-split       items: {committed} done, {committed} cached, {3 - committed} to do |"
                in out), out
        assert re.search(r"caption-filter   items: \d+ done, \d+ cached, \d+ to do \(upstream not finished\)", out), out
    finally:
        run.send_signal(signal.SIGCONT)
        try:
            run.wait(timeout=300)
        finally:
            if run.poll() is None:
                run.kill()
    assert run.returncode == 0, err.read_text()

    # the progress lines (stderr is a file here, not a terminal): counts and the time left
    progress = err.read_text()
    assert re.search(r"shot-split: 1/3 items \(0 failed rows\), \d+:\d\d:\d\d elapsed, about \d+:\d\d:\d\d left",
                     progress), progress
    assert "scrape: 4/4 items (1 failed rows)" in progress

    after = status(workdir)  # the run is over: its lock is gone, last-run.json names its sources
    assert "locked" not in after
    assert "shot-split       items: 3 done, 3 cached, 0 to do" in after


def test_status_beside_a_killed_runs_lock_says_so_and_counts_what_it_committed(tmp_path, local_videos):
    sources = local_videos(2)
    (tmp_path / "cfg.toml").write_text(f"sources = {sources!r}\nworkers = 1\npart_items = 1\n".replace("'", '"'))
    workdir = tmp_path / "w"
    run = subprocess.Popen([sys.executable, "-m", "app.cli", "run", "--until", "shot-split", "--no-progress",
                            "--workdir", str(workdir), "--config", str(tmp_path / "cfg.toml")], cwd=ROOT,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                           env={**os.environ, "PYTHONPATH": str(ROOT)})
    parts = workdir / "manifests" / "shot-split"
    deadline = time.monotonic() + 120
    while run.poll() is None and time.monotonic() < deadline and not (parts.exists() and any(parts.glob("_*.commit"))):
        time.sleep(0.02)
    run.kill()  # the lock stays behind, naming a dead pid
    run.wait()
    committed = len(list(parts.glob("_*.commit")))
    assert committed >= 1 and (workdir / "run.lock").exists()

    out = status(workdir)
    assert f"locked by pid {run.pid} on " in out and "(not running: a killed run's lock" in out
    assert f"sources (2): {sources[0]}, {sources[1]}" in out
    assert f"shot-split       items: {committed} done, {committed} cached, {2 - committed} to do |" in out, out
