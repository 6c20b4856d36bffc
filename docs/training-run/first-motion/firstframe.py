"""Diagnostic: at the first frame of W2's validation wall flights (no history), does the
model's yaw rate (wy) have the sign of the planner's first-second turn? Own images vs another flight's."""
import sys, json, tempfile, dataclasses
from pathlib import Path
import numpy as np, torch
sys.path.insert(0, "/work/main")
from train.checkpoint import read_checkpoint
from train.registry import model_entry
from train.trainer import Trainer, config_from_dict
ds = "/work/r13/W2/dataset"
rep = {f["trajectory_id"]: f for f in json.load(open("/work/r13/W2/synth_report.json"))["flights"]}
for ck in sys.argv[1:]:
    ckpt = read_checkpoint(ck)
    saved = dict(ckpt.meta["train_config"]); saved[ckpt.kind] = dataclasses.asdict(model_entry(ckpt.kind).config_class.from_dict(ckpt.meta["model_config"]))
    config = config_from_dict({**saved, "init_from": str(ckpt.path), "progress": False, "device": "cpu"}, str(ckpt.path))
    with tempfile.TemporaryDirectory() as tmp:
        tr = Trainer(ds, Path(tmp) / "r", config); tr.setup()
        vs, m = tr.val_set, tr.model.eval()
        tids = vs.m.trajectory_id[vs.window_traj]
        wall = np.array([rep[t].get("open_side_turn") is not None for t in tids]) & (vs.window_start == 0)
        idx = np.flatnonzero(wall)
        b = vs.batch(idx)
        perm = np.roll(np.arange(len(idx)), len(idx) // 2)
        blind = dict(b); blind["dino"], blind["depth"] = b["dino"][perm], b["depth"][perm]
        with torch.no_grad():
            p = m(b)["pred"]; q = m(blind)["pred"]
            hid, read = m.frame_hidden(b); ant = m.anticipation(hid[:, :, m.config.boa_index], read)
            hidq, _ = m.frame_hidden(blind); antq = m.anticipation(hidq[:, :, m.config.boa_index], read)
        truth = b["motion"][:, :6, :, 4].sum((1, 2))  # first 2 s of yaw rate
        side = np.array([rep[t]["obstacle_ahead"]["open_side"] for t in tids[idx]])
        flip = b["flip"].numpy()
        for name, x in (("k0 f0 own", p[:, 0, 0, 4]), ("k0 f0 blind", q[:, 0, 0, 4]), ("pred f0", p[:, 0, :, 4].mean(1)), ("blind f0", q[:, 0, :, 4].mean(1)),
                        ("ant f0", ant[:, 0, 4]), ("ant blind f0", antq[:, 0, 4]),
                        ("pred f3", p[:, 3, :, 4].mean(1)), ("truth f0", b["motion"][:, 0, :, 4].mean(1))):
            agree = (np.sign(x.numpy()) == np.sign(truth.numpy())).mean()
            print(f"{Path(ck).name} {name}: n={len(idx)} sign agrees with 2-s truth {agree:.2f}; "
                  f"corr {np.corrcoef(x.numpy(), truth.numpy())[0,1]:+.2f}; mean|x| {x.abs().mean():.3f} truth std {truth.std()/30:.3f}")
        print("open side left: truth 2-s sum mean", truth[torch.from_numpy(side == 'left')].mean().item(), "right", truth[torch.from_numpy(side == 'right')].mean().item())
        k0 = p[:, 0, 0, 4]; k0b = q[:, 0, 0, 4]
        print("k0 f0 own", k0[:8].numpy().round(3), "blind", k0b[:8].numpy().round(3), "truth", b["motion"][:8, 0, 0, 4].numpy().round(3))
        # linear probe: can frame-0 depth (and dino) tell the open side? fit on train-split wall flights
        ts = tr.train_set
        tt = ts.m.trajectory_id[ts.window_traj]
        widx = np.flatnonzero([rep[t].get("open_side_turn") is not None for t in tt])
        r = {"start_u": np.zeros(len(widx)), "flip": np.zeros(len(widx), bool), "noise": np.zeros((len(widx), 384), np.float32), "target_u": None}
        bt = ts.batch(widx, r)
        ytr = np.array([rep[t]["obstacle_ahead"]["open_side"] == "left" for t in tt[widx]])
        yva = side == "left"
        from numpy.linalg import lstsq
        for feat in ("depth", "dino"):
            Xtr = bt[feat][:, 0].flatten(1).numpy(); Xva = b[feat][:, 0].flatten(1).numpy()
            mu, sd = Xtr.mean(0), Xtr.std(0) + 1e-6
            A = np.c_[(Xtr - mu) / sd, np.ones(len(Xtr))]; lam = 10.0
            w = np.linalg.solve(A.T @ A + lam * np.eye(A.shape[1]), A.T @ (2 * ytr - 1.0))
            pv = np.c_[(Xva - mu) / sd, np.ones(len(Xva))] @ w
            print(f"probe {feat} frame0 -> open side: train n={len(ytr)} val acc {((pv > 0) == yva).mean():.2f} (left share {yva.mean():.2f})")
