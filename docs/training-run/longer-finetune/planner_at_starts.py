"""Diagnostic: what would the planner that labels the training flights do on an evaluation
report's obstacle-ahead starts? From each start (same scene, pose and block as the report's
episode) it flies the reactive planner (sim/planner.py) with a level intent along the camera's
view at the policy's own first-second speed, and compares the heading it has turned after
1 s and 2 s with the policy's, by block distance.
python planner_at_starts.py REPORT.json POLICY"""
import collections
import json
import math
import sys

import numpy as np

sys.path.insert(0, "/work/main")
from poses import FPS
from poses.quaternion import to_matrix
from sim.env import load_world
from sim.planner import Intent, ReactivePlanner
from sim.scenes import SceneId
from sim.starts import episode_start

report = json.load(open(sys.argv[1]))
policy = sys.argv[2]
rows = collections.defaultdict(list)


def turned(headings, seconds):
    h = np.unwrap(np.asarray(headings))
    return math.degrees(abs(h[min(len(h) - 1, int(FPS * seconds))] - h[0]))


for e in (e for e in report["episodes"] if e["policy"] == policy):
    kind, _, seed = e["scene"].rpartition("-")
    scene = SceneId(kind, int(seed))
    placed, (center, quat), info = episode_start(load_world(scene), scene, e["start"], False, "obstacle-ahead")
    assert np.allclose(center, e["start_center"], atol=1e-6), "not the report's start"
    forward = to_matrix(np.asarray(quat))[:, 2]
    heading = math.atan2(forward[1], forward[0])
    path = np.asarray(e["path"]["centers"])
    speed = np.linalg.norm(np.diff(path[: FPS + 1], axis=0), axis=1).mean() * FPS  # m/s, first second
    plan = ReactivePlanner(placed.collider).fly(center, heading, speed, lambda s: Intent(heading, 0.0, speed), 2 * FPS + 1)
    v = np.diff(path[:, :2], axis=0)
    flown = np.arctan2(v[:, 1], v[:, 0])
    d = info["obstacle"]["distance_m"]
    rows[min(int(d // 10) * 10, 30)].append((turned(plan.headings, 1), turned(plan.headings, 2), turned(flown, 1),
                                            turned(flown, 2), bool(plan.avoiding[:FPS].any()), e["collided"],
                                            turned(plan.headings, 1 / 3), turned(flown, 1 / 3)))
print(f"{policy} on {sys.argv[1]}: planner from the same starts, level along the view at the policy's speed")
for lo in sorted(rows):
    r = np.array(rows[lo], float)
    print(f"block {lo}-{lo + 10} m: n={len(r):3d} planner turned after 1 s {r[:, 0].mean():5.1f}° (median "
          f"{np.median(r[:, 0]):5.1f}°), 2 s {r[:, 1].mean():5.1f}°; manoeuvre in the first second {100 * r[:, 4].mean():5.1f} % | "
          f"policy 1 s {r[:, 2].mean():5.1f}°, 2 s {r[:, 3].mean():5.1f}°, collided {100 * r[:, 5].mean():5.1f} % | "
          f"first frame (1/3 s): planner {r[:, 6].mean():5.1f}°, policy {r[:, 7].mean():5.1f}°")
