import json
import os
import subprocess
import sys
from pathlib import Path

from tests.conftest import shared

ROOT = Path(__file__).resolve().parents[1]


def pipeline(*args, cwd):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "app.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True)


def test_run_until_shot_split_then_read_the_clips_back_as_json(tmp_path):
    video = shared("shots", "testvideo.mp4")
    dry = pipeline("run", "--until", "shot-split", "--source", str(video), "--workdir", "w", "--dry-run",
                   cwd=tmp_path)
    assert dry.returncode == 0, dry.stderr
    assert "scrape           1 items known: 0 cached, 1 to do" in dry.stdout
    assert not (tmp_path / "w" / "manifests").exists()  # a dry run runs nothing

    run = pipeline("run", "--until", "shot-split", "--source", str(video), "--workdir", "w",
                   "--no-progress", cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    assert "caption-filter" not in run.stdout  # --until stops there

    shown = pipeline("show", "shot-split", "--json", "--workdir", "w", cwd=tmp_path)
    clips = [json.loads(line) for line in shown.stdout.splitlines()]
    assert [round(c["start_s"], 3) for c in clips][:4] == [0.0, 1.001, 6.006, 13.146]
    assert all(c["status"] == "ok" and c["duration_s"] <= 10 for c in clips)
    assert {c["video_path"] for c in clips} == {str(video.resolve())}

    status = pipeline("status", "--workdir", "w", cwd=tmp_path)
    assert "shot-split       items: 1 done, 1 cached, 0 to do" in status.stdout
    assert "caption-filter   items: 0 done, 0 cached, 5 to do" in status.stdout


def test_params_lists_docstrings_and_bad_input_is_a_clear_error(tmp_path):
    params = pipeline("params", cwd=tmp_path)
    assert "threshold = 27.0  ContentDetector threshold" in params.stdout
    bad = pipeline("run", "--workdir", "w", "--source", "x", "--set", "shot-split.nope=1", cwd=tmp_path)
    assert bad.returncode == 2 and "unknown params ['nope']" in bad.stderr
    nothing = pipeline("run", "--workdir", "w", cwd=tmp_path)
    assert nothing.returncode == 2 and "no sources" in nothing.stderr


def test_exit_status_strict_and_params_marks(tmp_path):
    missing = str(tmp_path / "videos" / "gone.mp4")
    run = pipeline("run", "--until", "scrape", "--source", missing, "--workdir", "w", "--no-progress",
                   cwd=tmp_path)
    assert run.returncode == 0, run.stderr  # the run finished; its failure is a row
    assert "FileNotFoundError" in run.stdout and "gone.mp4: no such file or folder" in run.stdout
    strict = pipeline("run", "--until", "scrape", "--source", missing, "--workdir", "w2", "--no-progress",
                      "--strict", cwd=tmp_path)
    assert strict.returncode == 1
    nan = pipeline("run", "--workdir", "w", "--source", missing, "--set", "ukf-threshold.threshold=NaN",
                   cwd=tmp_path)
    assert nan.returncode == 2 and "--set" in nan.stderr and "threshold" in nan.stderr
    typo = pipeline("run", "--workdir", "w", "--source", missing, "--set", "shot-splitt.threshold=3",
                    cwd=tmp_path)
    assert typo.returncode == 2 and "shot-splitt" in typo.stderr
    params = pipeline("params", cwd=tmp_path).stdout
    threads = next(line for line in params.splitlines() if line.strip().startswith("threads ="))
    assert "execution only" in threads
    assert "execution only" not in next(l for l in params.splitlines() if l.strip().startswith("fps ="))


def test_unlock_refuses_a_live_run_and_status_names_the_holder(tmp_path):
    import time

    from pipeline.lock import RunLock

    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; sys.path.insert(0, sys.argv[1]);"
                               "from pipeline.lock import RunLock; from pathlib import Path;"
                               "RunLock(Path(sys.argv[2])).acquire(); print('held', flush=True); time.sleep(60)",
                               str(ROOT), str(tmp_path / "w")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        refused = pipeline("unlock", "--workdir", "w", cwd=tmp_path)
        assert refused.returncode == 3 and "live pid" in refused.stderr
        forced = pipeline("unlock", "--workdir", "w", "--force", cwd=tmp_path)
        assert forced.returncode == 3  # --force is for other hosts, never a live local run
        assert RunLock(tmp_path / "w").holder()["pid"] == holder.pid
    finally:
        holder.kill()
        holder.wait()
    time.sleep(0.1)
    freed = pipeline("unlock", "--workdir", "w", cwd=tmp_path)
    assert freed.returncode == 0 and f"pid {holder.pid}" in freed.stdout


def test_score_trajectory_names_the_file_in_every_error(tmp_path):
    nan = tmp_path / "nan.tum"
    nan.write_text("0 0 0 0 0 0 0 1\n0.1 nan 0 0 0 0 0 1\n0.2 1 0 0 0 0 0 1\n")
    out = pipeline("score-trajectory", str(nan), cwd=tmp_path)
    assert out.returncode == 2 and "nan.tum" in out.stderr and "NaN" in out.stderr and "pose 1" in out.stderr
    garbage = tmp_path / "garbage.tum"
    garbage.write_text("hello world\n")
    out = pipeline("score-trajectory", str(garbage), cwd=tmp_path)
    assert out.returncode == 2 and "garbage.tum:1" in out.stderr
    model = tmp_path / "model"
    model.mkdir()
    (model / "images.bin").write_bytes(b"\x05\x00\x00\x00\x00\x00\x00\x00\x01")
    out = pipeline("score-trajectory", str(model), cwd=tmp_path)
    assert out.returncode == 2 and "images.bin" in out.stderr and "truncated" in out.stderr
