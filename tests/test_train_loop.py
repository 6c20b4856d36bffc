"""Training: overfitting, exact resume, DDP = one process, the CLI, the Policy wrapper."""
from __future__ import annotations

import csv
import json
import socket
import time

import numpy as np
import pytest
import torch

import train.testing
from app.cli import main
from poses.path import integrate
from train.checkpoint import read_checkpoint
from train.infer import LearnedPolicy
from train.testing import make_tiny_manifest
from train.trainer import Trainer, load_config


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    yield from train.testing.one_thread()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("work")
    return make_tiny_manifest(root, videos=2, per_video=2, frames=(60, 45, 50, 40))


def settings(kind: str, **extra) -> list[str]:
    base = {"model": kind, "backbones": "tiny", "batch_size": 4, "grad_accum": 1, "progress": "false",
            "log_every": 1, "eval_every": 1000, "checkpoint_every": 1000, "data.val_fraction": 0.0,
            f"{kind}.hidden_size": 64, f"{kind}.n_layer": 2, f"{kind}.n_head": 2, f"{kind}.dropout": 0.0}
    base.update(extra)
    return [f"{k}={v}" for k, v in base.items()]


@pytest.mark.parametrize("kind", ["dvgformer", "rt1"])
def test_each_model_overfits_the_tiny_manifest(dataset, tmp_path, kind):
    # the plain motion head (a residual one starts at copy-previous, already near the floor here)
    plain = {"dvgformer.residual_motion": "false"} if kind == "dvgformer" else {}
    config = load_config(None, settings(kind, max_steps=80, lr=3e-3, warmup_fraction=0.05,
                                        **{"data.flip_prob": 0.0}, **plain))
    Trainer(dataset, tmp_path / "warm", load_config(None, settings(kind, max_steps=1)), log=lambda *a: None).run()
    start = time.time()  # features cached by the warm-up run: this is training only
    trainer = Trainer(dataset, tmp_path / kind, config, log=lambda *a: None)
    trainer.run()
    elapsed = time.time() - start
    losses = [loss for _, loss in trainer.history]
    final = float(np.mean(losses[-5:]))
    print(f"\n{kind}: L1 {losses[0]:.3f} → {final:.3f} in {len(losses)} steps, {elapsed:.1f} s")
    assert final < 0.3 * losses[0]


def test_resume_after_a_kill_continues_exactly(dataset, tmp_path, monkeypatch):
    common = settings("dvgformer", max_steps=10, batch_size=2, grad_accum=1, checkpoint_every=3,
                      **{"dvgformer.dropout": 0.1, "data.val_fraction": 0.5, "eval_every": 4})
    whole = Trainer(dataset, tmp_path / "whole", load_config(None, common), log=lambda *a: None)
    whole.run()

    real_step = Trainer.train_step

    def killed_at_six(self, step):
        if step == 5:
            raise KeyboardInterrupt  # a kill during step 6: the checkpoint of step 3 survives
        return real_step(self, step)

    monkeypatch.setattr(Trainer, "train_step", killed_at_six)
    with pytest.raises(KeyboardInterrupt):
        Trainer(dataset, tmp_path / "cut", load_config(None, common), log=lambda *a: None).run()
    monkeypatch.undo()
    assert read_checkpoint(tmp_path / "cut").meta["step"] == 3
    resumed = Trainer(dataset, tmp_path / "cut", load_config(None, common), resume=True, log=lambda *a: None)
    resumed.run()
    assert resumed.history[0][0] == 3
    assert resumed.history == whole.history[3:]  # bit for bit: dropout, flips, noise, schedule
    a = read_checkpoint(tmp_path / "whole").weights
    b = read_checkpoint(tmp_path / "cut").weights
    assert all(torch.equal(a[k], b[k]) for k in a)
    with (tmp_path / "cut" / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == list(range(1, 11))
    assert [r["val_loss"] != "" for r in rows] == [s % 4 == 0 or s == 10 for s in range(1, 11)]
    with pytest.raises(ValueError, match="different config"):
        Trainer(dataset, tmp_path / "cut", load_config(None, common + ["lr=0.5"]), resume=True).setup()
    # a checkpoint from before the translation mask trained every translation: resuming it
    # names the field and its two values, and resumes once the old behaviour is asked for
    meta_file = tmp_path / "cut" / "checkpoint" / "checkpoint.json"
    saved = json.loads(meta_file.read_text())
    del saved["train_config"]["data"]["mask_unobservable_translation"]
    meta_file.write_text(json.dumps(saved))
    with pytest.raises(ValueError, match="data.mask_unobservable_translation: checkpoint False, now True"):
        Trainer(dataset, tmp_path / "cut", load_config(None, common), resume=True).setup()
    old = common + ["data.mask_unobservable_translation=false"]
    Trainer(dataset, tmp_path / "cut", load_config(None, old), resume=True, log=lambda *a: None).setup()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_gloo_processes_give_the_single_process_losses(dataset, tmp_path):
    import torch.multiprocessing as mp

    common = {"max_steps": 4, "grad_accum": 2, "data.flip_prob": 0.5}
    Trainer(dataset, tmp_path / "warm", load_config(None, settings("dvgformer", max_steps=1)), log=lambda *a: None).run()
    single = Trainer(dataset, tmp_path / "single", load_config(None, settings("dvgformer", batch_size=2, **common)),
                     log=lambda *a: None)
    single.run()
    result = tmp_path / "ddp.json"
    mp.spawn(train.testing.ddp_worker, nprocs=2, join=True,
             args=(2, free_port(), str(dataset), str(tmp_path / "ddp"),
                   settings("dvgformer", batch_size=1, **common), str(result)))
    ddp = json.loads(result.read_text())
    assert ddp["world"] == 2
    assert [s for s, _ in ddp["history"]] == [s for s, _ in single.history] == [0, 1, 2, 3]
    np.testing.assert_allclose([l for _, l in ddp["history"]], [l for _, l in single.history], rtol=1e-5)


def test_the_cli_trains_and_the_policy_drives(dataset, tmp_path, capsys):
    out = tmp_path / "rt1"
    args = ["train", "--dataset", str(dataset), "--model", "rt1", "--out", str(out)]
    for s in settings("rt1", max_steps=3):
        args += ["--set", s]
    assert main(args) == 0
    text = capsys.readouterr().out
    summary = json.loads(text[text.index("{\n"):])
    assert summary["steps"] == 3 and summary["parameters"] > 0
    assert (out / "checkpoint" / "model.safetensors").is_file() and (out / "metrics.csv").is_file()
    assert not list(out.glob(".staging-*"))  # published whole, nothing left half-written
    assert main(args + ["--resume"]) == 0  # nothing left to do: it says so and exits 0
    assert "nothing to do" in capsys.readouterr().out
    dvg = tmp_path / "dvg"
    Trainer(dataset, dvg, load_config(None, settings("dvgformer", max_steps=2)), log=lambda *a: None).run()

    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (35, 168, 294, 3), dtype=np.uint8)

    def episode(policy, fpv):
        position, quat, actions = np.zeros(3), np.array([1.0, 0, 0, 0]), []
        policy.reset({"image": images[0], "position": position, "quat": quat, "step": 0, "fpv": fpv}, fpv=fpv)
        for t in range(35):  # 35 frames: past the 30-frame context, into the second chunk
            obs = {"image": images[t], "position": position, "quat": quat, "step": 5 * t, "fpv": fpv}
            a = policy.select_action(obs)
            assert a.shape == (5, 6) and np.isfinite(a).all()
            actions.append(a)
            p, q = integrate(position, quat, a[:, :3], a[:, 3:])
            position, quat = p[-1], q[-1]
        return np.array(actions)

    for run in (out, dvg):
        a = episode(LearnedPolicy.from_checkpoint(run / "checkpoint", seed=1), fpv=True)
        b = episode(LearnedPolicy.from_checkpoint(run / "checkpoint", seed=1), fpv=True)
        np.testing.assert_array_equal(a, b)  # same seed, same path
    c = episode(LearnedPolicy.from_checkpoint(dvg, seed=2), fpv=True)
    assert np.abs(c - a).max() > 1e-6  # another <Cond> noise, another path
