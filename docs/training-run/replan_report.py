"""The synth_report.json of a subset_export.py dataset: re-plan its flights (no rendering)
with the sim/ code the synth ran, and summarise them with that code's flight_summary /
synth_report. Every re-planned flight's key must equal a trajectory of the dataset
(``key_mismatches`` in the summary says how many did not).

    git archive a7a1495 | tar -x -C /tmp/old          # the code the 800-flight synth ran
    python docs/training-run/replan_report.py /tmp/old S/synth_report.json   # for S/dataset, 190 flights, seed 0
"""
import sys, json, time
sys.path.insert(0, sys.argv[1])
import sim.synth as ss
from sim.env import load_world, json_safe
from manifests.hashing import sha256_json
import pyarrow.parquet as pq
print(ss.__file__, flush=True)
t = pq.read_table(sys.argv[2].rsplit("/", 1)[0] + "/dataset/trajectories.parquet").to_pandas()
ids = set(t.trajectory_id)
config = ss.SynthConfig(flights=len(ids), seed=0)  # the subset is a prefix of the scene plan
flights, bad = [], 0
for scene, indices in ss.scene_plan(config):
    t0 = time.time()
    world = load_world(scene, config.scene, config.shading, config.clearance_m)
    for index, flight, spec in ss.scene_flights(world, scene, indices, config):
        key = sha256_json(spec)
        row = {"clip_id": f"synth/{spec['scene']}/{spec['index']}-{flight.kind}", "trajectory_id": key[:32]}
        if key[:32] not in ids:
            bad += 1
        flights.append(ss.flight_summary(world, flight, row))
    print(scene, f"{time.time()-t0:.0f}s", "mismatches so far", bad, flush=True)
flights.sort(key=lambda f: f["clip_id"])
report = ss.synth_report(flights)
report["summary"]["key_mismatches"] = bad
open(sys.argv[2], "w").write(json.dumps(json_safe(report), indent=1))
print("done", bad, json.dumps(report["summary"])[:400])
