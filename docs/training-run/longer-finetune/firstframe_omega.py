"""Diagnostic: the yaw rate each policy flew in the first frame (steps k0..k4) of an obstacle-ahead
report's episodes with the block 10-20 m away, from the path's camera quaternions, in units of the
pick's motion std of omega_y (its checkpoint normaliser): comparable with blockframe.py's |k0|.
python firstframe_omega.py REPORT.json"""
import json
import sys

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, "/work/main")
from poses.quaternion import to_matrix

report = json.load(open(sys.argv[1]))
ckpt = "/work/main/docs/training-run/longer-finetune/checkpoints/dvgformer-w2NH-step1000/checkpoint.json"
std_wy = json.load(open(ckpt))["normalizer"]["motion_std"][4]
for policy in dict.fromkeys(e["policy"] for e in report["episodes"]):
    rows = []
    for e in report["episodes"]:
        if e["policy"] == policy and 10 <= e["obstacle"]["distance_m"] < 20:
            R = to_matrix(np.asarray(e["path"]["quats"][:6]))
            rows.append([abs(Rotation.from_matrix(R[k].T @ R[k + 1]).as_rotvec()[1]) for k in range(5)])  # camera y
    a = np.array(rows)
    print(f"{policy}: blocks 10-20 m n={len(a)}; |omega_y| per step of the first frame (k0..k4), in motion std: "
          + " ".join(f"{x:.2f}" for x in a.mean(0) / std_wy))
