"""Re-score a finished `--preset cpu` run's checkpoint beside the reference predictors,
with the paired intervals of today's train/reference.py:

    python rescore.py DATASET RUN_DIR [KEY=VALUE ...]   (the run's own --set values)"""
import json
import sys

from train.reference import reference_l1
from train.trainer import Trainer, load_config

dataset, run, sets = sys.argv[1], sys.argv[2], sys.argv[3:]
trainer = Trainer(dataset, run, load_config(None, sets, preset="cpu"), resume=True, log=lambda *a: None)
trainer.setup()
report = reference_l1(trainer.train_set, trainer.val_set, trainer.model)
print(json.dumps({k: report[k] for k in ("val_windows", "constant", "copy_previous", "linear", "model")}, indent=1))
