"""pair_constant.py NEW_REPORT OLD_REPORT LABEL...: paired differences of LABEL (in NEW) against
the constant/other rows of OLD, over the same starts (deterministic evaluation: the same
scene, start and pose in both reports)."""
import json, sys
import numpy as np
sys.path.insert(0, '/work/main')
from sim.evaluate import paired_differences
new, old = json.load(open(sys.argv[1])), json.load(open(sys.argv[2]))
labels, others = sys.argv[3].split(","), sys.argv[4].split(",")
assert {k: new["config"][k] for k in ("scenes", "starts", "start_set", "scene_offset", "seconds")} == \
       {k: old["config"][k] for k in ("scenes", "starts", "start_set", "scene_offset", "seconds")}
recs = [e for e in new["episodes"] if e["policy"] in labels]
starts = {(e["scene"], e["start"]): e for e in recs}
for e in old["episodes"]:
    if e["policy"] in others:
        twin = starts[(e["scene"], e["start"])]
        assert np.allclose(twin["start_center"], e["start_center"])
        recs.append(e)
for p in paired_differences(recs, labels + others):
    if p["a"] in labels:
        print(p["a"], "-", p["b"], {k: (round(v["mean"], 2), round(v["low"], 2), round(v["high"], 2)) for k, v in p.items() if isinstance(v, dict)})
