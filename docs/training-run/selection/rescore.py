"""rescore.py SELDIR LABEL... : selection.json from a selection folder's two reports (current sim.selection)"""
import json, sys
sys.path.insert(0, '/work/main')
from sim.selection import FORWARD_SHARE, selection_report, selection_lines
d = sys.argv[1]
b = json.load(open(f'{d}/obstacle-ahead/report.json')); c = json.load(open(f'{d}/training/report.json'))
old = json.load(open(f'{d}/selection.json'))
labels = sys.argv[2:] or [r["candidate"] for r in old["candidates"]]
means = [json.load(open(f'{old["checkpoints"][l]}/checkpoint.json'))["normalizer"]["motion_mean"] for l in labels]
r = selection_report(b, c, labels, forward_floor=FORWARD_SHARE * min(m[2] for m in means), reference_motion=means[0])
r["checkpoints"] = old["checkpoints"]
json.dump(r, open(f'{d}/selection.json', 'w'), indent=1)
print("\n".join(selection_lines(r))); print("chosen", r["chosen"])
