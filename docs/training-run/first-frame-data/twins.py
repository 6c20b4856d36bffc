"""Blind twins of a closed-loop report (session 15's twins.py with its folders as arguments): each learned
policy's own mean local motion over its episodes of that start set (sim.selection.drift), flown blind as
constant:... on the same starts; then the paired differences (collision, passed) against the twin.
python twins.py fly REPORT_DIR OUT_DIR SET OFFSET POLICY...   |   python twins.py pair REPORT_DIR OUT_DIR SET OFFSET POLICY..."""
import json, subprocess, sys
import numpy as np
sys.path.insert(0, "/work/main")
from sim.selection import drift
mode, report, out, name, offset, labels = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4], sys.argv[5], sys.argv[6:]
held = json.load(open(f"{report}/report.json"))["episodes"]
if mode == "fly":
    specs = []
    for label in labels:
        mean = drift([e for e in held if e["policy"] == label], 0.5)["clear_mean_motion"]
        print(name, label, ",".join(f"{x:.5f}" for x in mean))
        specs += ["--policy", f"{label}-blind=constant:" + ",".join(f"{x:.5f}" for x in mean)]
    subprocess.run(["/work/main/.venv/bin/pipeline", "evaluate", *specs, "--start-set", name, "--scenes", "11",
                    "--starts", "10", "--scene-offset", offset, "--seconds", "10", "--resolution", "168x294",
                    "--jobs", "1", "--batch", "5", "--no-progress", "--no-plots", "--no-constant", "--out", out],
                   check=True, cwd="/work/main", stdout=subprocess.DEVNULL)
else:
    twin = json.load(open(f"{out}/report.json"))["episodes"]
    for label in labels:
        a = {(e["scene"], e["start"]): e for e in held if e["policy"] == label}
        b = {(e["scene"], e["start"]): e for e in twin if e["policy"] == label + "-blind"}
        keys = sorted(set(a) & set(b))
        for metric in ("collided", "passed"):
            x = np.array([float(bool(a[k][metric])) - float(bool(b[k][metric])) for k in keys]) * 100
            boot = x[np.random.default_rng(0).integers(0, len(x), (2000, len(x)))].mean(1)
            lo, hi = np.quantile(boot, [0.025, 0.975])
            tw = np.mean([bool(b[k][metric]) for k in keys]) * 100
            print(f"{name} {label} − twin: n={len(keys)} {metric}: twin {tw:.1f} %, difference {x.mean():+.1f} [{lo:+.1f}, {hi:+.1f}]")
