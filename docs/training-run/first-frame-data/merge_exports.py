"""Research helper (session 17): one final manifest from several `pipeline synth` exports of the
same image settings (W2 plus extra block-flight sets), for one `pipeline train --dataset`.
Files are hard links; stats.json is recomputed over the union (a run keeps its checkpoint's
normalisation with init_normalizer = true). The validation split is a hash of video_id
(train.data.video_split), so every source's validation videos stay validation videos.
python merge_exports.py OUT SRC_DATASET [SRC_DATASET ...]"""
import json
import os
import sys
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

sys.path.insert(0, "/work/main")
from dataset.export import dataset_statistics
from manifests.hashing import sha256_json

out, sources = Path(sys.argv[1]), [Path(s).resolve() for s in sys.argv[2:]]
assert not out.exists(), f"{out} exists"
infos = [json.loads((s / "stats.json").read_text()) for s in sources]
keys = ("motions_per_image", "image_size", "jpeg_quality")
assert all(tuple(map(str, (i[k] for k in keys))) == tuple(map(str, (infos[0][k] for k in keys))) for i in infos), \
    "sources made with other image settings"
(out / "frames").mkdir(parents=True)
rows, frame_tables, items, part = [], [], [], 0
for s in sources:
    rows.append(pq.read_table(s / "trajectories.parquet"))
    for f in sorted((s / "frames").glob("*.parquet")):
        os.link(f, out / "frames" / f"part-{part:05d}.parquet")
        frame_tables.append(pq.read_table(f))
        part += 1
    for sub in ("images", "depth", "tum"):
        for f in (s / sub).rglob("*"):
            if f.is_file():
                target = out / sub / f.relative_to(s / sub)
                target.parent.mkdir(parents=True, exist_ok=True)
                if not target.exists():
                    os.link(f, target)
    items += json.loads((s / "items.json").read_text())["normalize_items"]
table = pa.concat_tables(rows, promote_options="default")
assert len(set(table["trajectory_id"].to_pylist())) == len(table), "a trajectory in two sources"
pq.write_table(table, out / "trajectories.parquet")
stats = {**dataset_statistics(table, frame_tables), **{k: infos[0][k] for k in keys}}
(out / "stats.json").write_text(json.dumps(stats, indent=1))
items = sorted(map(tuple, items))
(out / "items.json").write_text(json.dumps({"normalize_items": items, "merged_from": [str(s) for s in sources]}))
(out / "VERSION").write_text(sha256_json({"merged": [s.name for s in sources], "items": items})[:32] + "\n")
print(f"{out}: {len(table)} trajectories from {', '.join(map(str, sources))}")
