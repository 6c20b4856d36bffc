"""Research helper (session 17): one table from several `pipeline evaluate` reports flown on the same
start set and starts (e.g. the incumbents first, new checkpoints later): per policy the means with
95 % bootstrap intervals, and the paired differences of each named policy against every other,
with sim.evaluate's own summarize / paired_differences (pairs matched by scene and start).
python pair_reports.py REPORT_DIR[,REPORT_DIR...] POLICY [POLICY ...]"""
import json
import sys

sys.path.insert(0, "/work/main")
from sim.evaluate import _cell, paired_differences, summarize

records, seen = [], set()
for folder in sys.argv[1].split(","):
    report = json.load(open(f"{folder}/report.json"))
    for e in report["episodes"]:
        key = (e["policy"], e["scene"], e["start"])
        if key not in seen:  # a policy in two reports: the first one's episodes
            seen.add(key)
            records.append(e)
named = sys.argv[2:]
policies = list(dict.fromkeys(r["policy"] for r in records))
starts = {(r["scene"], r["start"]) for r in records}
assert all(sum(r["policy"] == p for r in records) == len(starts) for p in policies), "reports on other starts"
summary = summarize(records)
cols = (("collided", "collision (%)", 1), ("dv", "Δv (%)", 2), ("dw", "Δω (%)", 2), ("passed", "passed (%)", 1))
print("| policy | episodes | " + " | ".join(c[1] for c in cols) + " |")
print("|---|---|" + "---|" * len(cols))
for p in policies:
    s = summary["policies"][p]
    print(f"| {p} | {s['episodes']} | " + " | ".join(_cell(s[k], d) if k in s else "–" for k, _, d in cols) + " |")
print()
print("| a − b | starts | collision | Δv | Δω | passed |")
print("|---|---|---|---|---|---|")
order = named + [p for p in policies if p not in named]
for row in paired_differences(records, order):
    if row["a"] not in named:
        continue
    cells = []
    for k, _, d in cols:
        st = row.get(k)
        cells.append("–" if st is None else _cell(st, d) + (" ✱" if st["low"] > 0 or st["high"] < 0 else ""))
    print(f"| {row['a']} − {row['b']} | {row['starts']} | " + " | ".join(cells) + " |")
