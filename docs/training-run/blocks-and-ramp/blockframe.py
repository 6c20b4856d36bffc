"""Diagnostic: W2's validation flights with a block ahead (obstacle_ahead, not a wall) that the
planner avoided by turning: what yaw does the model fly over the first 2 s, against the planner's?
The planner tries the + turn first at every angle (sim/planner.py options order), so its turns lean +;
training flips half the windows (data.flip_prob), which mirrors image and yaw together."""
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
for ck in sys.argv[1:]:
    ckpt = read_checkpoint(ck)
    saved = dict(ckpt.meta["train_config"]); saved[ckpt.kind] = dataclasses.asdict(model_entry(ckpt.kind).config_class.from_dict(ckpt.meta["model_config"]))
    config = config_from_dict({**saved, "init_from": str(ckpt.path), "progress": False, "device": "cpu"}, str(ckpt.path))
    with tempfile.TemporaryDirectory() as tmp:
        tr = Trainer(ds, Path(tmp) / "r", config); tr.setup()
        vs, m = tr.val_set, tr.model.eval()
        tids = vs.m.trajectory_id[vs.window_traj]
        sides = np.array([block_turn(rep[t]) for t in tids])
        idx = np.flatnonzero((sides != 0) & (vs.window_start == 0))
        b = vs.batch(idx)
        with torch.no_grad():
            p = m(b)["pred"]
        onset = np.array([rep[t]["manoeuvres"][0]["step"] // 5 for t in tids[idx]])
        ok = onset < p.shape[1] - 1
        r = np.arange(len(idx))[ok]; f0 = torch.as_tensor(onset[ok])
        truth = b["motion"][r, f0 + 1, :, 4].sum(1)  # the frame after the onset: the turn under way
        pred = p[r, f0, 0, 4]  # k0 at the onset frame: the first motion of the turn, history still straight
        print("onset frame quartiles", np.percentile(onset, [25, 50, 75]), "in window", ok.sum())
        z = onset[ok] == 0
        print(f"onset at frame 0: n={z.sum()}; |k0| model {pred[z].abs().mean():.2f} vs truth per motion {truth[z].abs().mean()/5:.2f}; "
              f"later onsets: n={(~z).sum()}; |k0| {pred[~z].abs().mean():.2f} vs {truth[~z].abs().mean()/5:.2f}")
        with torch.no_grad():
            hid, read = m.frame_hidden(b); ant = m.anticipation(hid[:, :, m.config.boa_index], read)
        a0 = ant[r, f0, 4]
        print(f"anticipation at onset: |guess| {a0.abs().mean():.2f} (frame-0 onsets {a0[z].abs().mean():.2f}); sign agrees {(np.sign(a0.numpy()) == np.sign(truth.numpy())).mean():.2f}")
        print(f"frame-0 onsets: k0 sign agrees {(np.sign(pred[z].numpy()) == np.sign(truth[z].numpy())).mean():.2f}, planner + share {(sides[idx][ok][z] > 0).mean():.2f}")
        print("k0 at onset: model", pred[:10].numpy().round(2), "truth next frame", truth[:10].numpy().round(2))
        print(f"{Path(ck).parent.parent.name}/{Path(ck).name}: n={len(idx)} block flights (val, window 0); planner turn + share "
              f"{(sides[idx] > 0).mean():.2f}; 2-s yaw truth mean|.| {truth.abs().mean():.3f}, model mean|.| {pred.abs().mean():.3f}; "
              f"sign agrees {(np.sign(pred.numpy()) == np.sign(truth.numpy())).mean():.2f}; model + share {(pred > 0).float().mean():.2f}")
    # the training split, as trained: flipped windows mirror the planner's lean
    ts = tr.train_set
    tt = ts.m.trajectory_id[ts.window_traj]
    s = np.array([block_turn(rep[t]) for t in tt])
    print(f"  train: {np.sum(s != 0)} block-flight windows, planner + share {(s[s != 0] > 0).mean():.2f}; flip_prob {config.data.flip_prob}")
