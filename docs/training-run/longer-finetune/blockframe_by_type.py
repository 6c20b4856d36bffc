"""Diagnostic (session 16): blockframe.py's first motion on the validation block flights, split into FPV dives
and the rest (the evaluation flies non-FPV), and by whether the planner turns in frame 0.
python blockframe_by_type.py CKPT"""
import sys, json, tempfile, dataclasses
from pathlib import Path
import numpy as np, torch
sys.path.insert(0, "/work/main")
from train.checkpoint import read_checkpoint
from train.registry import model_entry
from train.trainer import Trainer, config_from_dict
ds = "/work/r13/W2/dataset"
rep = {f["trajectory_id"]: f for f in json.load(open("/work/r13/W2/synth_report.json"))["flights"]}
def block_turn(f):
    if not f.get("obstacle_ahead") or f.get("open_side_turn") is not None or not f["manoeuvres"]:
        return 0
    return int(np.sign(f["manoeuvres"][0].get("turn_deg", 0.0)))
ck = sys.argv[1]
ckpt = read_checkpoint(ck)
saved = dict(ckpt.meta["train_config"]); saved[ckpt.kind] = dataclasses.asdict(model_entry(ckpt.kind).config_class.from_dict(ckpt.meta["model_config"]))
config = config_from_dict({**saved, "init_from": str(ckpt.path), "progress": False, "device": "cpu"}, str(ckpt.path))
with tempfile.TemporaryDirectory() as tmp:
    tr = Trainer(ds, Path(tmp) / "r", config); tr.setup()
    vs, m = tr.val_set, tr.model.eval()
    tids = vs.m.trajectory_id[vs.window_traj]
    sides = np.array([block_turn(rep[t]) for t in tids])
    idx = np.flatnonzero((sides != 0) & (vs.window_start == 0))
    onset = np.array([rep[t]["manoeuvres"][0]["step"] // 5 for t in tids[idx]])
    z = onset == 0
    b = vs.batch(idx)
    fpv = b["fpv"].numpy().astype(bool) if b["fpv"].dtype == torch.bool else (b["fpv"].numpy() == 1)
    types = np.array([rep[t]["type"] for t in tids[idx]])
    truth = b["motion"][np.arange(len(idx)), 1, :, 4].mean(1).abs().numpy()
    with torch.no_grad():
        p = m(b)["pred"]
    k0 = p[:, 0, 0, 4].abs().numpy()
    print("fpv codes", np.unique(b["fpv"].numpy(), return_counts=True))
    for name, sel in (("fpv_dive", types == "fpv_dive"), ("non-FPV", types != "fpv_dive")):
        for on, w in (("frame-0 onset", z), ("later onset", ~z)):
            k = sel & w
            print(f"{name:8s} {on:13s}: n={k.sum():2d} |k0| model {k0[k].mean():.2f}, planner next frame {truth[k].mean():.2f}")
