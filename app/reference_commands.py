"""``pipeline reference-l1``: the reference predictors' validation L1 (``train/reference.py``).

    pipeline reference-l1 --dataset W/dataset [--config train.toml] [--set KEY=VALUE ...]
                          [--out FILE]
    pipeline reference-l1 --dataset W/dataset --checkpoint RUN/checkpoint [--out FILE]

Constant (the training median), copy-previous and linear extrapolation, scored on the
validation windows, targets and ``loss_mask`` that ``pipeline train`` scores the models
on — the same ones for the same ``[data]`` settings (``--config`` / ``--set``, as for
``pipeline train``). ``pipeline train`` writes the same report, with the model's own L1
beside them, as ``OUT/reference_l1.json`` at the end of training; ``--checkpoint`` gives that report for
any saved checkpoint (a committed one, a step kept from a run), on the windows of the
config it was trained with, its own L1 and blindfolded L1 (``model.other_images``) included.
"""
from __future__ import annotations

import dataclasses
import json
import tempfile
from pathlib import Path


def add_parsers(sub) -> None:
    p = sub.add_parser("reference-l1", help="validation L1 of the constant, copy-previous and linear predictors",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", required=True, help="the final manifest folder (WORKDIR/dataset)")
    p.add_argument("--config", help="the training TOML whose [data] settings pick the windows")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a setting, e.g. --set data.val_fraction=0.2")
    p.add_argument("--checkpoint", help="also score this checkpoint (the windows of its training config; "
                   "--config/--set are not used then)")
    p.add_argument("--out", help="also write the JSON report to this file")
    p.set_defaults(func=cmd_reference_l1)


def cmd_reference_l1(args) -> int:
    from train.reference import reference_report_for
    from train.trainer import load_config

    if args.checkpoint:
        if args.config or args.set:
            raise ValueError("--checkpoint scores the windows of the checkpoint's own training config: "
                             "leave out --config and --set")
        report = checkpoint_report(args.dataset, args.checkpoint)
    else:
        report = reference_report_for(args.dataset, load_config(args.config, args.set))
    text = json.dumps(report, indent=1)
    if args.out:
        Path(args.out).write_text(text)
    print(text)
    return 0


def checkpoint_report(dataset: str, checkpoint: str, log=lambda *a: None) -> dict:
    """``reference_l1`` with the checkpoint's model, set up as its training run was (its
    config, features and split; the dataset's normalisation must be the checkpoint's)."""
    return checkpoint_reports(dataset, [checkpoint], log)[0]


def check_normalisation(dataset: str, ckpt, config) -> None:
    """Refuse a dataset whose ``stats.json`` gives another normalisation than the checkpoint
    was trained with, before any set-up: the set-up builds the dataset's feature cache
    (minutes) and would only then find it. A checkpoint trained with ``init_normalizer``
    keeps its own, whatever the dataset."""
    from train.data import Normalizer

    stats_path = Path(dataset) / "stats.json"
    if config.init_normalizer or not stats_path.is_file():
        return  # the trainer's own checks speak for a dataset without stats.json
    try:
        theirs = Normalizer.from_stats(json.loads(stats_path.read_text()), config.data.position_scale).to_dict()
    except (OSError, KeyError, TypeError, ValueError):
        return  # unreadable: the trainer's reader names the field
    if ckpt.meta.get("normalizer") != theirs:
        raise ValueError(f"{ckpt.path}: trained with normalisation {ckpt.meta.get('normalizer')}, but {stats_path} "
                         f"gives {theirs}: not the dataset it was trained on")


def checkpoint_reports(dataset: str, checkpoints: list[str], log=lambda *a: None) -> list[dict]:
    """``checkpoint_report`` for each of ``checkpoints``, in order. Consecutive checkpoints
    of one training config (a run's kept steps) share one set-up of its windows and
    features, the slow part; each one's weights are loaded into it in turn."""
    from train.checkpoint import read_checkpoint
    from train.reference import reference_l1
    from train.registry import model_entry
    from train.trainer import Trainer, config_from_dict

    reports, trainer, set_up_for = [], None, None
    with tempfile.TemporaryDirectory() as tmp:
        for checkpoint in checkpoints:
            ckpt = read_checkpoint(checkpoint)
            saved = dict(ckpt.meta.get("train_config") or {"model": ckpt.kind})
            # the architecture as the checkpoint stores it (fields added since take the value it was trained with)
            saved[ckpt.kind] = dataclasses.asdict(
                model_entry(ckpt.kind).config_class.from_dict(ckpt.meta["model_config"]))
            config = config_from_dict({**saved, "init_from": str(ckpt.path), "progress": False, "device": "cpu"},
                                      str(ckpt.path))
            check_normalisation(dataset, ckpt, config)
            key = json.dumps({**config.to_dict(), "init_from": ""}, sort_keys=True, default=str)
            if key == set_up_for:
                trainer.load_weights_from(trainer.model, str(ckpt.path))
            else:
                trainer = Trainer(dataset, Path(tmp) / f"run{len(reports)}", config, log=log)
                trainer.setup()  # loads init_from's weights
                set_up_for = key
            reports.append(reference_l1(trainer.train_set, trainer.val_set, trainer.model, trainer.device))
    return reports
