"""Reference validation L1s for a committed training run (docs/TRAINING-RUN.md): what
predictors that learn nothing score on the models' validation windows, targets and
``loss_mask``.

    python docs/training-run/reference_l1.py W/dataset [train.toml]

The same as ``pipeline reference-l1 --dataset W/dataset --config train.toml``
(``train/reference.py``: constant = the training median, copy-previous, linear
extrapolation 2a₋₁ − a₋₂); ``pipeline train`` writes it as ``OUT/reference_l1.json``.
(An earlier version of this script scored over ``motion_mask``, i.e. every component of
every real motion, where the models leave out the translation of trajectories with
``translation_observable = false``; on synthetic flights, which have none, the two agree.)
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from train.reference import reference_report_for  # noqa: E402
from train.trainer import load_config  # noqa: E402


def main(dataset: str, config: str | None = None) -> None:
    print(json.dumps(reference_report_for(dataset, load_config(config)), indent=1))


if __name__ == "__main__":
    main(*sys.argv[1:3])
