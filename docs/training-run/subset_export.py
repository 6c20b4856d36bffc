"""Export the first scenes a running (or finished) ``pipeline synth`` has written as their own
final manifest: the dataset that ``pipeline synth --flights K --seed S`` would give, without
planning or rendering the flights again.

    python docs/training-run/subset_export.py SOURCE_WORKDIR OUT_WORKDIR [--flights 800] [--seed 0]

Why (docs/TRAINING-RUN.md): the committed run's 800-flight synth was too slow on the shared
machine to finish before the deadline, so its first complete scenes were trained on. A
flight's folder (``media/synth/ab/<key>/``) is named by the sha256 of its spec and holds its
frames table and its world path (``flight.json``); ``sim.synth.write_flight`` skips the
rendering when the frames are there and computes the manifest row from the path alone, so
the rows here are the ones ``synthesize`` returns for those flights. Only a prefix of the
scene plan whose every flight is written is taken (``scene_plan`` of K flights is that
prefix), so the set is exactly ``--flights K``'s. ``OUT_WORKDIR/media`` is a link to the
source's media (the export hard-links images from it). No ``synth_report.json`` here: the
avoidance manoeuvres are known only to the planner (take the source run's report, filtered
by ``trajectory_id``, once it is written).
"""
from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pyarrow as pa

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
from dataset.export import export_dataset, image_info  # noqa: E402
from dataset.schema import VIEW_SCHEMA  # noqa: E402
from sim.render import parse_resolution  # noqa: E402
from sim.synth import FLIGHT_TYPES, PER_IMAGE, Flight, SynthConfig, scene_plan, write_flight  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("source", type=Path, help="the workdir pipeline synth writes")
    parser.add_argument("out", type=Path, help="the workdir to export the subset to")
    parser.add_argument("--flights", type=int, default=800, help="the source run's --flights")
    parser.add_argument("--seed", type=int, default=0, help="the source run's --seed")
    args = parser.parse_args()
    config = SynthConfig(flights=args.flights, seed=args.seed)
    written = defaultdict(dict)  # scene → index → flight folder
    for spec_file in (args.source / "media" / "synth").glob("*/*/flight.json"):
        if (spec_file.parent / "frames.parquet").is_file():
            spec = json.loads(spec_file.read_text())["spec"]
            if spec["seed"] == args.seed:
                written[spec["scene"]][spec["index"]] = spec_file
    prefix = []
    for scene, indices in scene_plan(config):
        if not all(i in written[str(scene)] for i in indices):
            break
        prefix.append((scene, indices))
    flights = sum(len(i) for _, i in prefix)
    if not flights:
        raise SystemExit(f"{args.source}: no complete scene yet")
    subset = SynthConfig(flights=flights, seed=args.seed)
    assert [(str(s), i) for s, i in scene_plan(subset)] == [(str(s), i) for s, i in prefix], "plan is not a prefix"
    args.out.mkdir(parents=True, exist_ok=True)
    media = args.out / "media"
    if not media.exists():
        media.symlink_to((args.source / "media").resolve(), target_is_directory=True)
    rows = []
    for scene, indices in prefix:
        for index in indices:
            saved = json.loads(written[str(scene)][index].read_text())
            spec = saved["spec"]
            assert spec["type"] in FLIGHT_TYPES and spec["resolution"] == subset.resolution
            flight = Flight(kind=spec["type"], centers=np.asarray(saved["centers_m"]), quats=np.asarray(saved["quats"]),
                            fpv=spec["type"] == "fpv_dive", params=saved["params"])
            row = write_flight(None, flight, spec, args.out, subset)  # frames exist: nothing is rendered
            assert Path(row["frames_path"]).parent.name == written[str(scene)][index].parent.name, "spec key differs"
            rows.append(row)
    view = pa.Table.from_pylist(rows, schema=VIEW_SCHEMA)
    link = export_dataset(view, args.out, images=image_info(PER_IMAGE, parse_resolution(subset.resolution),
                                                           subset.jpeg_quality))
    kinds = defaultdict(int)
    for r in rows:
        kinds[r["preset"].partition(":")[2]] += 1
    print(f"{flights} flights over {len(prefix)} scenes ({dict(sorted(kinds.items()))}) → {link}")


if __name__ == "__main__":
    main()
