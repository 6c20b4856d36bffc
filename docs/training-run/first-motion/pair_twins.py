"""Paired differences (collision, passed) between each DVGFormer policy of the held-out report and its blind twin
(twins.sh), matched by (scene, start); 95 % paired bootstrap over starts, as pipeline evaluate's."""
import json, sys
import numpy as np
for name in ("wall-ahead", "obstacle-ahead"):
    held = json.load(open(f"/work/r14/heldout-{name}/report.json"))["episodes"]
    twin = json.load(open(f"/work/r14/twins-{name}/report.json"))["episodes"]
    for label in ("dvgformer-f50", "dvgformer"):
        a = {(e["scene"], e["start"]): e for e in held if e["policy"] == label}
        b = {(e["scene"], e["start"]): e for e in twin if e["policy"] == label + "-blind"}
        keys = sorted(set(a) & set(b))
        for metric in ("collided", "passed"):
            x = np.array([float(bool(a[k][metric])) - float(bool(b[k][metric])) for k in keys]) * 100
            boot = x[np.random.default_rng(0).integers(0, len(x), (2000, len(x)))].mean(1)
            lo, hi = np.quantile(boot, [0.025, 0.975])
            tw = np.mean([bool(b[k][metric]) for k in keys]) * 100
            print(f"{name} {label} − twin: n={len(keys)} {metric}: twin {tw:.1f} %, difference {x.mean():+.1f} [{lo:+.1f}, {hi:+.1f}]")
