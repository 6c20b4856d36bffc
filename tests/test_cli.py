import json
import os
import subprocess
import sys
from pathlib import Path

from tests.conftest import shared

ROOT = Path(__file__).resolve().parents[1]


def pipeline(*args, cwd):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *args], cwd=cwd, env=env,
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
