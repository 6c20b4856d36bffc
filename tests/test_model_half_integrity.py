"""The model half's commands as a careless or hostile user runs them (issue 18): nothing
lost, nothing silently wrong, every bad value an exit-2 error naming the flag or file.
Each test here failed on the code before it (the kill -9 tests: test_model_half_kills.py)."""
from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

import train.testing
from app.cli import main
from pipeline.lock import RunLock
from train.testing import make_tiny_manifest
from train.trainer import Trainer, TrainingDiverged, load_config


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    yield from train.testing.one_thread()


def settings(kind: str = "dvgformer", **extra) -> list[str]:
    base = {"model": kind, "backbones": "tiny", "batch_size": 2, "grad_accum": 1, "progress": "false",
            "log_every": 1, "eval_every": 1000, "checkpoint_every": 1000, "data.val_fraction": 0.0,
            f"{kind}.hidden_size": 32, f"{kind}.n_layer": 1, f"{kind}.n_head": 2, "max_steps": 2}
    base.update(extra)
    return [f"{k}={v}" for k, v in base.items()]


def train_args(dataset, out, *extra, **overrides) -> list[str]:
    args = ["train", "--dataset", str(dataset), "--out", str(out), *extra]
    for s in settings(**overrides):
        args += ["--set", s]
    return args


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return make_tiny_manifest(tmp_path_factory.mktemp("w"), videos=2, per_video=1, frames=(45, 40))


@pytest.fixture(scope="module")
def run(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "dvg"
    Trainer(dataset, out, load_config(None, settings()), log=lambda *a: None).run()
    return out


def error_of(capsys) -> str:
    return capsys.readouterr().err


# -- data lost or overwritten ------------------------------------------------------------------
def test_synth_leaves_a_users_folder_at_workdir_dataset_alone(tmp_path, capsys):
    mine = tmp_path / "dataset" / "mine.txt"
    mine.parent.mkdir()
    mine.write_text("x")
    assert main(["synth", "--flights", "1", "--seconds", "1", "--workdir", str(tmp_path), "--no-progress"]) == 2
    assert "is not a dataset export" in error_of(capsys) and mine.read_text() == "x"
    from dataset.export import publish_export  # and the publishing step itself refuses it too
    from manifests.folders import ForeignFolderError

    staged = tmp_path / ".datasets" / ".tmp-x"
    staged.mkdir(parents=True)
    with pytest.raises(ForeignFolderError, match="left alone"):
        publish_export(staged, tmp_path, "v1")
    assert mine.read_text() == "x"


def test_synth_waits_for_nobody_holding_the_workdir(tmp_path, capsys):
    with RunLock(tmp_path):  # a live `pipeline run` of this workdir (this very process)
        assert main(["synth", "--flights", "1", "--seconds", "1", "--workdir", str(tmp_path), "--no-progress"]) == 3
    assert "locked by live pid" in error_of(capsys)
    assert not (tmp_path / "dataset").exists()


def test_an_empty_release_file_does_not_replace_a_good_dataset(tmp_path, capsys):
    import h5py

    good = make_tiny_manifest(tmp_path, videos=1, per_video=1, frames=(30,))
    before = pq.read_table(good / "trajectories.parquet").num_rows
    empty = tmp_path / "empty.h5"
    with h5py.File(empty, "w"):
        pass
    assert main(["import-release", str(empty), "--workdir", str(tmp_path)]) == 2
    err = error_of(capsys)
    assert "no trajectories to import" in err and "empty.h5" in err and "--force" in err
    assert pq.read_table(tmp_path / "dataset" / "trajectories.parquet").num_rows == before == 1


def test_train_refuses_an_existing_run_without_resume_or_force(dataset, run, tmp_path, capsys):
    import shutil

    out = tmp_path / "dvg"
    shutil.copytree(run, out)
    metrics = (out / "metrics.csv").read_text()
    weights = (out / "checkpoint" / "model.safetensors").read_bytes()
    assert main(train_args(dataset, out)) == 2
    assert "already holds a training run" in error_of(capsys)
    assert (out / "metrics.csv").read_text() == metrics
    assert (out / "checkpoint" / "model.safetensors").read_bytes() == weights
    assert main(train_args(dataset, out, "--force", max_steps=1)) == 0  # starting over is asked for
    assert len((out / "metrics.csv").read_text().splitlines()) == 2


def test_evaluate_replaces_a_report_whole_and_leaves_other_folders_alone(tmp_path, capsys):
    args = ["evaluate", "--policy", "straight", "--scenes", "1", "--starts", "1", "--seconds", "1",
            "--kinds", "plain", "--jobs", "1", "--no-plots", "--no-progress", "--resolution", "56x98",
            "--scene-size", "240"]
    out = tmp_path / "r"
    assert main(args + ["--out", str(out)]) == 0
    first = json.loads((out / "report.json").read_text())
    (out / "stale.txt").write_text("from the old report")
    assert main(args + ["--out", str(out), "--policy", "orbit"]) == 0
    second = json.loads((out / "report.json").read_text())
    assert len(second["policies"]) > len(first["policies"])
    assert not (out / "stale.txt").exists()  # the old folder went whole
    assert not list(tmp_path.glob(".staging-*"))
    foreign = tmp_path / "notes"
    foreign.mkdir()
    (foreign / "mine.txt").write_text("x")
    assert main(args + ["--out", str(foreign)]) == 2
    assert "did not write" in error_of(capsys) and (foreign / "mine.txt").read_text() == "x"


# -- silently wrong results ----------------------------------------------------------------------
def poisoned(dataset: Path, tmp_path: Path, column: str, value) -> Path:
    import shutil

    copy = tmp_path / "poisoned"
    shutil.copytree(dataset, copy, symlinks=False)
    part = sorted((copy / "frames").glob("*.parquet"))[0]
    frames = pq.read_table(part).to_pandas()
    frames.loc[7, column] = value
    pq.write_table(pq.read_table(part).from_pandas(frames, schema=pq.read_schema(part), preserve_index=False), part)
    return copy


def test_nan_poses_are_refused_naming_file_trajectory_and_frame(dataset, tmp_path, capsys):
    bad = poisoned(dataset, tmp_path, "x", np.nan)
    assert main(train_args(bad, tmp_path / "out")) == 2
    err = error_of(capsys)
    assert "column x is nan" in err and "frame 7" in err and "trajectory" in err and "frames" in err
    assert not (tmp_path / "out" / "checkpoint").exists()


def test_a_diverging_loss_stops_and_keeps_the_last_good_checkpoint(dataset, tmp_path, monkeypatch):
    real = Trainer.train_step

    def diverge_at_four(self, step):
        loss = real(self, step)
        if step == 3:  # as an exploding step would leave it: NaN weights and a NaN loss
            next(self.model.parameters()).data.fill_(float("nan"))
            return float("nan")
        return loss

    monkeypatch.setattr(Trainer, "train_step", diverge_at_four)
    trainer = Trainer(dataset, tmp_path / "run", load_config(None, settings(max_steps=6, checkpoint_every=2)),
                      log=lambda *a: None)
    with pytest.raises(TrainingDiverged, match="step 4: training loss nan.*last good checkpoint"):
        trainer.run()
    from train.checkpoint import read_checkpoint

    kept = read_checkpoint(tmp_path / "run")
    assert kept.meta["step"] == 2 and all(torch.isfinite(w).all() for w in kept.weights.values())
    assert not (tmp_path / "run" / "run.lock").exists()


def test_resume_on_another_dataset_is_refused(dataset, run, tmp_path, capsys):
    import shutil

    out = tmp_path / "dvg"
    shutil.copytree(run, out)
    other = make_tiny_manifest(tmp_path / "other", videos=2, per_video=1, frames=(45, 40), seed=5)
    assert main(train_args(other, out, "--resume")) == 2
    err = error_of(capsys)
    assert "--resume on another dataset" in err and "dataset version" in err


def test_a_policy_name_must_match_the_checkpoints_model(run, tmp_path, capsys):
    assert main(["evaluate", "--policy", f"rt1:{run / 'checkpoint'}", "--out", str(tmp_path / "r")]) == 2
    err = error_of(capsys)
    assert "holds a dvgformer model, not rt1" in err and not (tmp_path / "r").exists()


def test_a_non_finite_action_ends_the_episode_as_a_failure():
    from sim.env import DroneEnv, EnvConfig
    from sim.evaluate import run_episode

    class NaNPolicy:
        def reset(self, observation, fpv=None):
            self.t = 0

        def select_action(self, observation):
            self.t += 1
            return np.full((5, 6), np.nan if self.t == 3 else 0.0)

    from sim.env import pose_from_angles
    from tests.test_sim_evaluate import wall_scene

    env = DroneEnv(EnvConfig(seconds=3.0, resolution="56x98"))
    record = run_episode(env, NaNPolicy(), wall_scene(30.0), 0, pose=pose_from_angles([0, 0, 0], 0, 0))
    assert record["collided"] and record["invalid_action"] == "non-finite action at step 10"
    assert record["steps"] == 10


# -- unclear errors ---------------------------------------------------------------------------
def damaged_checkpoints(run: Path, root: Path) -> dict[str, Path]:
    import shutil

    cases = {}

    def copy(name):
        target = root / name
        shutil.copytree(run / "checkpoint", target)
        cases[name] = target
        return target

    weights = copy("truncated") / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:100])
    (copy("no-weights") / "model.safetensors").unlink()
    meta = copy("no-kind") / "checkpoint.json"
    data = json.loads(meta.read_text())
    del data["model_kind"]
    meta.write_text(json.dumps(data))
    (copy("garbage-json") / "checkpoint.json").write_text("{not json")
    meta = copy("wrong-shape") / "checkpoint.json"
    data = json.loads(meta.read_text())
    data["model_config"]["hidden_size"] = 64
    meta.write_text(json.dumps(data))
    from safetensors.torch import load_file, save_file

    weights_file = copy("nan-weights") / "model.safetensors"  # a diverged run's weights
    weights = load_file(str(weights_file))
    weights[next(k for k, v in weights.items() if v.is_floating_point())].fill_(float("nan"))
    save_file(weights, str(weights_file))
    (root / "empty-dir").mkdir()
    cases["empty-dir"] = root / "empty-dir"
    (root / "empty.pt").write_bytes(b"")
    cases["empty.pt"] = root / "empty.pt"
    return cases


def test_damaged_checkpoints_are_exit_2_naming_the_file(run, dataset, tmp_path, capsys):
    for name, path in damaged_checkpoints(run, tmp_path / "bad").items():
        assert main(["evaluate", "--policy", f"dvgformer:{path}", "--out", str(tmp_path / "r")]) == 2, name
        err = error_of(capsys)
        assert str(path) in err and "Traceback" not in err, (name, err)
        if name == "nan-weights":
            assert "NaN or inf" in err, err
        if path.is_dir() and name not in ("empty-dir", "wrong-shape"):  # as a run to resume (it builds the model from its train config)
            out = tmp_path / f"resume-{name}"
            out.mkdir()
            os.symlink(path, out / "checkpoint")
            assert main(train_args(dataset, out, "--resume")) == 2, name
            err = error_of(capsys)
            assert "checkpoint" in err and "Traceback" not in err, (name, err)


def broken_dataset(dataset: Path, tmp_path: Path, case: str) -> Path:
    import shutil

    copy = tmp_path / case
    shutil.copytree(dataset, copy)
    if case == "bad-stats":
        (copy / "stats.json").write_text('{"motion_mean": [0, 1]}')
    elif case == "no-frames":
        shutil.rmtree(copy / "frames")
    elif case in ("no-qw", "no-video-id"):
        name, column = (("frames", "qw") if case == "no-qw" else ("trajectories.parquet", "video_id"))
        for part in ([*sorted((copy / "frames").glob("*.parquet"))] if name == "frames" else [copy / name]):
            table = pq.read_table(part)
            pq.write_table(table.drop_columns([column]), part)
    elif case == "missing-images":
        shutil.rmtree(copy / "images")
    elif case == "zero-rows":
        table = pq.read_table(copy / "trajectories.parquet")
        pq.write_table(table.slice(0, 0), copy / "trajectories.parquet")
    return copy


@pytest.mark.parametrize("case, words", [("bad-stats", "stats.json: motion_mean"), ("no-frames", "frames: missing"),
                                         ("no-qw", "missing columns ['qw']"),
                                         ("no-video-id", "missing columns ['video_id']"),
                                         ("missing-images", "images are missing"),
                                         ("zero-rows", "no trajectories")])
def test_broken_datasets_are_exit_2_naming_file_and_field(dataset, tmp_path, capsys, case, words):
    broken = broken_dataset(dataset, tmp_path, case)
    assert main(train_args(broken, tmp_path / "out")) == 2
    err = error_of(capsys)
    assert words in err and str(broken) in err and "Traceback" not in err, err


def test_an_out_that_is_a_file_or_under_one_is_exit_2(dataset, tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("x")
    for out in (afile, afile / "sub"):
        assert main(train_args(dataset, out)) == 2
        assert f"--out {out}" in error_of(capsys)
    assert afile.read_text() == "x"


@pytest.mark.parametrize("argv, words", [
    (["synth", "--flights", "1", "--seconds", "inf"], "--seconds: Input should be a finite number"),
    (["synth", "--flights", "1", "--scene-size", "nan"], "--scene-size: Input should be a finite number"),
    (["synth", "--flights", "0"], "--flights: Input should be greater than or equal to 1"),
    (["synth", "--flights", "1", "--obstacle-share", "1.5"], "--obstacle-share: Input should be less than or equal to 1"),
    (["synth", "--flights", "1", "--obstacle-share", "nan"], "--obstacle-share: Input should be a finite number"),
    (["evaluate", "--policy", "straight", "--seconds", "inf"], "--seconds: Input should be a finite number"),
    (["evaluate", "--policy", "orbit:0"], "--policy orbit:0: orbit:RADIUS must be a finite number > 0"),
    (["evaluate", "--policy", "straight:nan"], "--policy straight:nan: straight:SPEED must be a finite number"),
    (["evaluate", "--policy", ","], "--policy: no policy given"),
    (["evaluate", "--policy", "straight", "--resolution", "0x0"], "--resolution '0x0'"),
    (["evaluate", "--policy", "nosuch"], "--policy nosuch: unknown policy"),
])
def test_bad_values_are_exit_2_naming_the_flag(tmp_path, capsys, argv, words):
    where = ["--workdir", str(tmp_path / "w")] if argv[0] == "synth" else ["--out", str(tmp_path / "r")]
    assert main(argv + where) == 2
    err = error_of(capsys)
    assert words in err and "Traceback" not in err, err
    assert not (tmp_path / "w" / "dataset").exists() and not (tmp_path / "r").exists()


def test_import_release_needs_no_extra():
    import tomllib

    project = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["project"]
    assert any(r.startswith("h5py") for r in project["dependencies"])  # a plain `pip install .` has it


# -- checkpoints are data ------------------------------------------------------------------------
class Payload:
    """What a planted checkpoint.pt can do when unpickled: run code (here: write a file)."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.write_text, (self.marker, "pwned"))


def plant(path: Path, marker: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"model_kind": "dvgformer", "model_config": {}, "model": {}, "normalizer": Payload(marker)}, path)
    return path


def test_a_pickle_payload_is_refused_and_runs_nothing(dataset, tmp_path, capsys):
    marker = tmp_path / "pwned.txt"
    evil = plant(tmp_path / "evil.pt", marker)
    pickle.loads(pickle.dumps(Payload(tmp_path / "control.txt")))  # the payload works when unpickled
    assert (tmp_path / "control.txt").read_text() == "pwned"
    assert main(["evaluate", "--policy", f"dvgformer:{evil}", "--out", str(tmp_path / "r")]) == 2
    assert "pickled checkpoint" in error_of(capsys)
    run = tmp_path / "run"
    plant(run / "checkpoint.pt", marker)
    assert main(train_args(dataset, run, "--resume")) == 2
    err = error_of(capsys)
    assert "pickled checkpoint" in err and "pipeline convert-checkpoint" in err
    assert main(["convert-checkpoint", str(evil)]) == 2  # weights_only refuses the payload's global
    assert "not a checkpoint this command can read safely" in error_of(capsys)
    assert not marker.exists()


def old_pickle_checkpoint(run: Path, path: Path) -> Path:
    """``run``'s checkpoint as the pickle-era trainer saved it (torch.save of one dict)."""
    import random

    from train.checkpoint import read_checkpoint, restore_rng, unflatten_optimizer

    ckpt = read_checkpoint(run, training_state=True)
    meta = ckpt.meta
    rng = restore_rng(ckpt.training, meta["rng"])
    assert isinstance(rng["python"], tuple) and random.getstate()[0] == rng["python"][0]
    torch.save({"step": meta["step"], "model_kind": meta["model_kind"], "model_config": meta["model_config"],
                "model": ckpt.weights, "optimizer": unflatten_optimizer(ckpt.training, meta["optimizer"]),
                "scheduler": meta["scheduler"], "normalizer": meta["normalizer"], "backbones": meta["backbones"],
                "backbone_revision": meta["backbone_revision"], "train_config": meta["train_config"],
                "world_size": 1, "rng": rng}, path)
    return path


def test_an_old_pickle_converts_and_the_run_resumes(dataset, tmp_path, capsys):
    cut = tmp_path / "cut"  # a run stopped after step 1 of 2
    Trainer(dataset, cut, load_config(None, settings()), log=lambda *a: None).run(stop_after=1)
    out = tmp_path / "old-run"
    out.mkdir()
    old = old_pickle_checkpoint(cut, out / "checkpoint.pt")
    (out / "metrics.csv").write_text((cut / "metrics.csv").read_text())
    assert main(train_args(dataset, out, "--resume")) == 2
    assert f"pipeline convert-checkpoint {old} --out {out / 'checkpoint'}" in error_of(capsys)
    assert main(["convert-checkpoint", str(old), "--dataset", str(dataset)]) == 0
    assert (out / "checkpoint" / "checkpoint.json").is_file()
    from train.checkpoint import read_checkpoint

    a, b = read_checkpoint(cut).weights, read_checkpoint(out).weights
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert main(train_args(dataset, out, "--resume")) == 0
    assert read_checkpoint(out).meta["step"] == 2
