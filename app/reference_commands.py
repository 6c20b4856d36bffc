"""``pipeline reference-l1``: the reference predictors' validation L1 (``train/reference.py``).

    pipeline reference-l1 --dataset W/dataset [--config train.toml] [--set KEY=VALUE ...]
                          [--out FILE]

Constant (the training median), copy-previous and linear extrapolation, scored on the
validation windows, targets and ``loss_mask`` that ``pipeline train`` scores the models
on — the same ones for the same ``[data]`` settings (``--config`` / ``--set``, as for
``pipeline train``). ``pipeline train`` writes the same report, with the model's own L1
beside them, as ``OUT/reference_l1.json`` at the end of training.
"""
from __future__ import annotations

import json
from pathlib import Path


def add_parsers(sub) -> None:
    p = sub.add_parser("reference-l1", help="validation L1 of the constant, copy-previous and linear predictors",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", required=True, help="the final manifest folder (WORKDIR/dataset)")
    p.add_argument("--config", help="the training TOML whose [data] settings pick the windows")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a setting, e.g. --set data.val_fraction=0.2")
    p.add_argument("--out", help="also write the JSON report to this file")
    p.set_defaults(func=cmd_reference_l1)


def cmd_reference_l1(args) -> int:
    from train.reference import reference_report_for
    from train.trainer import load_config

    report = reference_report_for(args.dataset, load_config(args.config, args.set))
    text = json.dumps(report, indent=1)
    if args.out:
        Path(args.out).write_text(text)
    print(text)
    return 0
