"""Closed-loop diagnostic of an obstacle-ahead report: per policy and block distance, the
collision and pass rates and how far the path's heading has turned after 1 s and 2 s.
python turn_by_distance.py REPORT.json [POLICY ...]"""
import collections
import json
import sys

import numpy as np

report = json.load(open(sys.argv[1]))
episodes = collections.defaultdict(list)
for e in report["episodes"]:
    episodes[e["policy"]].append(e)
for policy in sys.argv[2:] or list(episodes):
    rows = []
    for e in episodes[policy]:
        c = np.asarray(e["path"]["centers"])
        v = np.diff(c[:, :2], axis=0)
        h = np.unwrap(np.arctan2(v[:, 1], v[:, 0]))
        turned = lambda s: np.degrees(abs(h[min(len(h) - 1, int(15 * s))] - h[0])) if len(h) > 1 else 0.0
        rows.append((e["obstacle"]["distance_m"], e["collided"], e["passed"], turned(1), turned(2)))
    r = np.array(rows, float)
    for lo, hi in ((10, 20), (20, 30), (30, 40)):
        m = (r[:, 0] >= lo) & (r[:, 0] < hi)
        print(f"{policy:14s} block {lo}-{hi} m: n={m.sum():3d} collision {100 * r[m, 1].mean():5.1f} % "
              f"passed {100 * r[m, 2].mean():5.1f} % turned after 1 s {r[m, 3].mean():5.1f}°, 2 s {r[m, 4].mean():5.1f}°")
