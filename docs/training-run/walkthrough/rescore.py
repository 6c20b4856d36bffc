"""Re-score a finished run's checkpoint beside the reference predictors (with the paired
intervals of today's train/reference.py): python rescore.py DATASET RUN_DIR [--set k=v ...]"""
import json, sys
from train.trainer import Trainer, load_config
from train.reference import reference_l1
dataset, run = sys.argv[1], sys.argv[2]
sets = [a.split("=", 1)[0] + "=" + a.split("=", 1)[1] for a in sys.argv[3:]]
cfg = load_config(None, sets, preset="cpu")
t = Trainer(dataset, run, cfg, resume=True, log=lambda *a: None)
t.setup()
rep = reference_l1(t.train_set, t.val_set, t.model, t.device if hasattr(t, "device") else "cpu")
print(json.dumps({k: rep[k] for k in ("val_windows", "constant", "copy_previous", "linear", "model")}, indent=1))
