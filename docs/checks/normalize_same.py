"""Today's normalize code (dataset.sample / dataset.images) on an older workdir's own
ukf-threshold rows: are the frame tables and stored JPEG bytes what that commit wrote?

    python docs/checks/normalize_same.py OLD_DEMO_DIR [WHERE_IT_RAN]

(the folder given to `pipeline demo --workdir`; normalize's default params: 3 images a
second, 168x294, JPEG quality 95). Exit 1 if any frame table differs.

Issue 17's check that moving the frame table and image store into dataset/ changed no byte."""
import glob, sys, tempfile
from pathlib import Path
import numpy as np, pyarrow.parquet as pq, pyarrow as pa
from dataset.images import fit, store_jpeg
from dataset.sample import frame_table, normalized_path
from poses.io import read_path_table
from poses.video import frames_at
OLD = sys.argv[1]  # a workdir an older commit's `make demo` / `pipeline run` wrote
WAS = sys.argv[2] if len(sys.argv) > 2 else OLD  # where that workdir was when it ran (paths in its rows)
fix = lambda p: p.replace(WAS.rstrip("/") + "/", OLD.rstrip("/") + "/")
ukf = pa.concat_tables([pq.read_table(p) for p in glob.glob(f"{OLD}/work/manifests/ukf-threshold/*.parquet")]).to_pylist()
norm = pa.concat_tables([pq.read_table(p) for p in glob.glob(f"{OLD}/work/manifests/normalize/*.parquet")]).to_pylist()
norm = {r["clip_id"]: r for r in norm if r["status"] == "ok"}
media = Path(tempfile.mkdtemp()) / "media"
changed = 0
for row in ukf:
    if row["status"] != "ok":
        continue
    old = pq.read_table(fix(norm[row["clip_id"]]["frames_path"]))
    t, c, q, interp = read_path_table(fix(row["segment_path"]))
    pos, rel_q, v, w = normalized_path(c, q, row["scale"])
    idx = list(range(0, len(t), 5))
    imgs = frames_at(fix(row["video_path"]), [float(t[i]) for i in idx])
    stored = {i: store_jpeg(fit(im[:, :, ::-1], (168, 294)), media, 95) for i, im in zip(idx, imgs)}
    new = frame_table(norm[row["clip_id"]]["trajectory_id"], pos, rel_q, v, w, t, 5, stored, interp)
    shared = [n for n in old.column_names if n in new.column_names]
    diffs = {}
    for n in shared:
        a, b = old[n].to_pylist(), new[n].to_pylist()
        if a == b:
            continue
        try:
            d = float(np.nanmax(np.abs(np.array(a, float) - np.array(b, float))))
        except (TypeError, ValueError):
            d = "differs"
        diffs[n] = d
    changed += bool(diffs)
    print(row["clip_id"], len(t), "frames; columns only old:", sorted(set(old.column_names) - set(new.column_names)),
          "only new:", sorted(set(new.column_names) - set(old.column_names)), "differing:", diffs or "none")
sys.exit(1 if changed else 0)
