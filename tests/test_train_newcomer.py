"""What a newcomer sees from `pipeline train` (issue 22): a CPU preset and the projected end."""
from __future__ import annotations

import re

import pytest

import train.testing
from app.cli import main
from train.testing import make_tiny_manifest


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    yield from train.testing.one_thread()


def test_the_cpu_preset_is_the_committed_runs_size(capsys):
    assert main(["train", "--preset", "cpu", "--show-config"]) == 0
    text = capsys.readouterr().out
    assert 'backbones = "tiny"' in text and "batch_size = 8" in text and "max_steps = 300" in text
    assert re.search(r"\[dvgformer\]\n(.*\n)*?  hidden_size = 128", text)
    assert main(["train", "--preset", "cpu", "--set", "max_steps=50", "--show-config"]) == 0  # --set on top
    assert "max_steps = 50" in capsys.readouterr().out


def test_training_prints_its_projected_end(tmp_path, capsys):
    dataset = make_tiny_manifest(tmp_path / "w", videos=2, per_video=1, frames=(45, 40))
    args = ["train", "--dataset", str(dataset), "--out", str(tmp_path / "run"), "--preset", "cpu"]
    for s in ("max_steps=9", "batch_size=2", "dvgformer.hidden_size=32", "dvgformer.n_layer=1",
              "dvgformer.n_head=2", "progress=false", "data.val_fraction=0"):
        args += ["--set", s]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "9 steps to run (0 done of 9)" in out
    match = re.search(r"([\d.]+) s/step over steps 2–6; 3 steps left, projected end \d\d:\d\d \(in ([\d.]+) min", out)
    assert match and float(match.group(1)) > 0, out
