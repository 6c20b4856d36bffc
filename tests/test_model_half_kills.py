"""kill -9 of the model half's commands at seeded moments (issue 18), as
tests/test_resume.py does for `pipeline run`: afterwards the old result or the new one,
whole; no process of the command left; and after the next run no temporary left."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from tests.test_resume import assert_gone

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def pipeline(argv: list[str], marker: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "DRONEMOTION_TEST_RUN": marker, "OMP_NUM_THREADS": "1"}
    return subprocess.Popen([sys.executable, "-m", "app.cli", *argv], env=env, cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def finish(argv: list[str]) -> float:
    """Run to the end; returns its wall time."""
    started = time.monotonic()
    proc = pipeline(argv, uuid.uuid4().hex)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err.decode()[-3000:]
    return time.monotonic() - started


def killed_runs(argv: list[str], wall_s: float, seed: int, kills: int = 3):
    """Start ``argv`` ``kills`` times and kill -9 it at seeded moments within its wall time;
    yields after each kill, once every process of it is gone."""
    rng = np.random.default_rng(seed)
    for moment in sorted(rng.uniform(0.3, 0.95, kills) * wall_s):
        marker = uuid.uuid4().hex
        proc = pipeline(argv, marker)
        time.sleep(moment)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        assert_gone(marker, f"{argv[0]} killed at {moment:.2f} s")
        yield moment


def no_temporaries(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if p.name.startswith((".staging-", ".tmp-", ".dataset-link-"))
            or p.name.endswith(".tmp.mp4") or p.name == "run.lock" or p.name.endswith(".lock") and p.is_file()]


def dataset_version(workdir: Path) -> str:
    from dataset.export import export_state

    assert export_state(workdir) is None, export_state(workdir)
    return (workdir / "dataset" / "VERSION").read_text().strip()


def test_kill_9_of_synth(tmp_path):
    w = tmp_path / "w"
    base = ["synth", "--flights", "2", "--per-scene", "2", "--seconds", "2", "--scene-size", "240", "--jobs", "1",
            "--no-progress", "--workdir", str(w)]
    finish(base + ["--seed", "0"])
    old = dataset_version(w)
    new_argv = base + ["--seed", "1"]
    wall = finish(new_argv)
    new = dataset_version(w)
    finish(base + ["--seed", "0"])  # back to old: the kills below interrupt a replacement
    seen = set()
    for _ in killed_runs(new_argv, wall, seed=18):
        seen.add(dataset_version(w))
        assert seen <= {old, new}, seen
    finish(new_argv)
    assert dataset_version(w) == new
    assert not no_temporaries(w) and [p.name for p in (w / ".datasets").iterdir()] == [new]


def test_kill_9_of_evaluate(tmp_path):
    out = tmp_path / "r"
    base = ["evaluate", "--scenes", "1", "--starts", "2", "--seconds", "2", "--kinds", "plain", "--jobs", "1",
            "--resolution", "56x98", "--scene-size", "240", "--no-progress", "--no-constant", "--out", str(out)]
    old_argv, new_argv = base + ["--policy", "straight"], base + ["--policy", "straight", "--policy", "orbit"]
    finish(old_argv)
    wall = finish(new_argv)
    finish(old_argv)

    def which() -> str:
        report = json.loads((out / "report.json").read_text())
        for record in report["episodes"]:  # a whole report: every file it names is there
            assert (out / record["plot"]).is_file()
        plots = {p.relative_to(out).as_posix() for p in out.rglob("*.png")}
        assert plots == {r["plot"] for r in report["episodes"]}  # and nothing of another run
        return "new" if len(report["policies"]) == 2 else "old"

    assert which() == "old"
    for _ in killed_runs(new_argv, wall, seed=19):
        assert which() in ("old", "new")
    finish(new_argv)
    assert which() == "new" and not no_temporaries(tmp_path)


def test_kill_9_of_train(tmp_path):
    from train.checkpoint import read_checkpoint
    from train.testing import make_tiny_manifest

    dataset = make_tiny_manifest(tmp_path / "w", videos=2, per_video=1, frames=(45, 40))
    out = tmp_path / "run"
    sets = {"model": "dvgformer", "backbones": "tiny", "batch_size": 2, "grad_accum": 1, "progress": "false",
            "log_every": 1, "checkpoint_every": 1, "data.val_fraction": 0.0, "dvgformer.hidden_size": 32,
            "dvgformer.n_layer": 1, "dvgformer.n_head": 2}
    argv = ["train", "--dataset", str(dataset), "--out", str(out)]
    for k, v in sets.items():
        argv += ["--set", f"{k}={v}"]
    finish(argv + ["--set", "max_steps=2"])
    old = read_checkpoint(out).weights
    new_argv = argv + ["--set", "max_steps=12", "--force"]
    wall = finish(new_argv)
    finish(argv + ["--set", "max_steps=2", "--force"])
    for _ in killed_runs(new_argv, wall, seed=20):
        ckpt = read_checkpoint(out, training_state=True)  # whole, whichever it is
        meta = ckpt.meta
        if meta["train_config"]["max_steps"] == 2:
            assert all((ckpt.weights[k] == old[k]).all() for k in old)
        else:
            assert 1 <= meta["step"] <= 12
    # a killed run is resumed, and ends where an uninterrupted one does
    resume = [a for a in new_argv if a != "--force"] + ["--resume"]
    proc = pipeline(resume, uuid.uuid4().hex)
    _, err = proc.communicate(timeout=600)
    if proc.returncode != 0:  # the last kill came before the new run's first checkpoint
        assert "different config" in err.decode(), err.decode()[-2000:]
        finish(new_argv)
    assert read_checkpoint(out).meta["step"] == 12 and not no_temporaries(out)


def test_kill_9_of_import_release(tmp_path):
    from tests.test_release import write_release_h5

    h5 = write_release_h5(tmp_path / "release.h5")
    w = tmp_path / "w"
    old_argv = ["import-release", str(h5), "--workdir", str(w), "--limit", "1"]
    new_argv = ["import-release", str(h5), "--workdir", str(w)]
    finish(old_argv)
    old = dataset_version(w)
    wall = finish(new_argv)
    new = dataset_version(w)
    finish(old_argv)
    for _ in killed_runs(new_argv, wall, seed=21):
        assert dataset_version(w) in (old, new)
    finish(new_argv)
    assert dataset_version(w) == new and not no_temporaries(w)
