"""Diagnostic (session 17): the first motion of a block flight at its own start, two routes.

For synth flights with a block ahead whose planner turns in frame 0, compare the model's k0
(first motion of frame 0, yaw component omega_y, normalised) teacher-forced on the
dataset's frame (train route: stored JPEG + stored depth, dataset features) with the
policy's k0 from the simulator reset at the same pose in the same world with the same
block (policy route: rendered observation -> JPEG round trip -> extractor -> decoder).
Also the anticipation guess and what foresight 0.5 flies in that frame.
python samestart.py CKPT WORKDIR FLIGHTS SEED TYPES
"""
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, "/work/main")
from app.sim_commands import _scene_config
from sim.env import DroneEnv, EnvConfig, load_world
from sim.scenes import SceneId
from sim.synth import SynthConfig, scene_flights
from train.checkpoint import read_checkpoint
from train.infer import LearnedPolicy
from train.registry import model_entry
from train.trainer import Trainer, config_from_dict

ck, workdir, n_flights, seed, types = sys.argv[1], Path(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4]), sys.argv[5]
types = tuple(t for t in types.split(",") if t)
rep = {f["trajectory_id"]: f for f in json.load(open(workdir / "synth_report.json"))["flights"]}
config = SynthConfig(flights=n_flights, seed=seed, types=types, scene=_scene_config(480), obstacle_share=1.0)

ckpt = read_checkpoint(ck)
saved = dict(ckpt.meta["train_config"])
saved[ckpt.kind] = dataclasses.asdict(model_entry(ckpt.kind).config_class.from_dict(ckpt.meta["model_config"]))
tconf = config_from_dict({**saved, "init_from": str(ckpt.path), "progress": False, "device": "cpu", "init_normalizer": True,
                          "feature_cache": str(workdir / "features"), "data": {**saved["data"], "val_fraction": 0.5}},
                         str(ckpt.path))
WY = 4
with tempfile.TemporaryDirectory() as tmp:
    tr = Trainer(str(workdir / "dataset"), Path(tmp) / "r", tconf)
    tr.setup()
    m = tr.model.eval()
    teacher = {}
    for ds in (tr.train_set, tr.val_set):
        tids = ds.m.trajectory_id[ds.window_traj]
        idx = np.flatnonzero(ds.window_start <= 0)  # train: -1, drawn per step; batch() without random starts at 0
        for lo in range(0, len(idx), 16):
            sel = idx[lo:lo + 16]
            b = ds.batch(sel)
            with torch.no_grad():
                p = m(b)["pred"]
                hid, read = m.frame_hidden(b)
                ant = m.anticipation(hid[:, :, m.config.boa_index], read)
            for j, i in enumerate(sel):
                teacher[tids[i]] = {"k0": p[j, 0, :, WY].numpy(), "guess": float(ant[j, 0, WY]),
                                    "truth": b["motion"][j, :2, :, WY].numpy()}

policy = LearnedPolicy.from_checkpoint(ck, foresight=0.0)
blend = LearnedPolicy.from_checkpoint(ck, foresight=0.5, ramp=True)
env = DroneEnv(EnvConfig(split="train"))
rows = []
by_scene = {}
for tid, f in rep.items():
    scene, index = f["clip_id"].split("/")[1], int(f["clip_id"].split("/")[2].split("-")[0])
    by_scene.setdefault(scene, []).append((index, tid))
for scene, items in by_scene.items():
    kind, _, s = scene.rpartition("-")
    sid = SceneId(kind, int(s))
    world = load_world(sid, config.scene, config.shading, config.clearance_m)
    wanted = dict(items)
    for index, flight, spec in scene_flights(world, sid, sorted(wanted), config):
        tid = wanted[index]
        f = rep[tid]
        if tid not in teacher or not f.get("obstacle_ahead") or not f["manoeuvres"]:
            continue
        onset = f["manoeuvres"][0]["step"] // 5
        obs, _ = env.reset(options={"scene": flight.world, "pose": (flight.centers[0], flight.quats[0])})
        out = {}
        for name, pol in (("own", policy), ("blend", blend)):
            pol.reset(obs, fpv=False)
            pol.select_action(obs)
            out[name] = pol.decoder.frames[-1]["motion"][0, :, WY].numpy()
        dec = policy.decoder
        rows.append({"tid": tid, "type": f["type"], "onset": onset, "turn": f["manoeuvres"][0].get("turn_deg", 0.0),
                     "dist": f["obstacle_ahead"].get("distance_m"),
                     "tf_k0": float(teacher[tid]["k0"][0]), "tf_guess": teacher[tid]["guess"],
                     "truth0": float(np.abs(teacher[tid]["truth"][0]).mean()),
                     "truth1": float(np.abs(teacher[tid]["truth"][1]).mean()),
                     "sign_ok": float(np.sign(teacher[tid]["k0"][0]) == np.sign(teacher[tid]["truth"][:2].sum())),
                     "pol_k0": float(out["own"][0]), "pol_frame": float(np.abs(out["own"]).mean()),
                     "blend_frame": float(np.abs(out["blend"]).mean())})
r = {k: np.array([x[k] for x in rows]) for k in rows[0] if k not in ("tid", "type")}
for name, sel in (("frame-0 onset", r["onset"] == 0), ("later onset", r["onset"] > 0)):
    if not sel.any():
        continue
    print(f"{name}: n={sel.sum()} | teacher-forced |k0| {np.abs(r['tf_k0'][sel]).mean():.2f}, policy route |k0| "
          f"{np.abs(r['pol_k0'][sel]).mean():.2f} (max |diff| {np.abs(r['tf_k0'] - r['pol_k0'])[sel].max():.3f}); "
          f"policy frame-0 mean|w_y| own {r['pol_frame'][sel].mean():.2f}, blend 0.5 ramp {r['blend_frame'][sel].mean():.2f}; "
          f"guess |.| {np.abs(r['tf_guess'][sel]).mean():.2f}; truth frame 0 {r['truth0'][sel].mean():.2f}, frame 1 "
          f"{r['truth1'][sel].mean():.2f}; k0 sign agrees with the planner's turn {r['sign_ok'][sel].mean():.2f}; block {np.nanmean(r['dist'][sel].astype(float)):.1f} m")
json.dump(rows, open(workdir / f"samestart-{Path(ck).parent.parent.name}-{Path(ck).name}.json", "w"), default=float, indent=1)
