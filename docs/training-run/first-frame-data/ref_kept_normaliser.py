"""reference-l1 --checkpoint for a checkpoint scored on a re-rendered copy of its dataset whose stats.json
differs from its normaliser in float dust (W2 regenerated: motion means equal to ~1e-6): the checkpoint's
normaliser is kept (init_normalizer), as a run trained with init_normalizer = true is scored.
python ref_kept_normaliser.py DATASET CKPT OUT.json"""
import dataclasses, json, sys, tempfile
from pathlib import Path
sys.path.insert(0, "/work/main")
from train.checkpoint import read_checkpoint
from train.reference import reference_l1
from train.registry import model_entry
from train.trainer import Trainer, config_from_dict
dataset, ck, out = sys.argv[1:4]
ckpt = read_checkpoint(ck)
saved = dict(ckpt.meta["train_config"])
saved[ckpt.kind] = dataclasses.asdict(model_entry(ckpt.kind).config_class.from_dict(ckpt.meta["model_config"]))
config = config_from_dict({**saved, "init_from": str(ckpt.path), "progress": False, "device": "cpu",
                           "init_normalizer": True}, str(ckpt.path))
with tempfile.TemporaryDirectory() as tmp:
    tr = Trainer(dataset, Path(tmp) / "r", config, log=print)
    tr.setup()
    report = reference_l1(tr.train_set, tr.val_set, tr.model, tr.device)
Path(out).write_text(json.dumps(report, indent=1))
print(json.dumps({k: report[k] for k in report if k != "model"} | {"model_l1": report.get("model", {}).get("l1")}, indent=1)[:3000])
