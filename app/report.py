"""What a workdir holds, in words: hours down the pipeline and dataset statistics."""
from __future__ import annotations

import json

import pyarrow.compute as pc


def stage_hours(pipe) -> list[tuple[str, int, float]]:
    """The paper's Table 3 for this workdir: (stage, items, hours) down the pipeline."""
    out = []

    def hours(table, column="duration_s"):
        return float(sum(v for v in table[column].to_pylist() if v)) / 3600

    def status(table, value):
        return table.filter(pc.equal(table["status"], value))

    scrape = pipe.current_view("scrape")
    landscape = status(scrape, "ok")
    portrait = scrape.filter(pc.match_substring(pc.fill_null(scrape["reason"], ""), "portrait"))
    out.append(("raw videos", landscape.num_rows + portrait.num_rows,
                hours(landscape) + hours(portrait)))
    out.append(("w/o portrait", landscape.num_rows, hours(landscape)))
    for name, label, column in (("caption-filter", "clips w/o dialog", "duration_s"),
                                ("sfm", "reconstructed", "duration_s"),
                                ("normalize", "after filtering", "trajectory_duration_s")):
        if name in pipe.by_name:
            ok_ = status(pipe.current_view(name), "ok")
            out.append((label, ok_.num_rows, hours(ok_, column)))
    return out


def print_dataset_statistics(pipe) -> None:
    print("hours down the pipeline (the paper's Table 3):")
    for label, items, hours in stage_hours(pipe):
        print(f"  {label:<18} {items:>8} items  {hours:10.4f} h")
    stats_path = pipe.workdir / "dataset" / "stats.json"
    if not stats_path.exists():
        return
    stats = json.loads(stats_path.read_text())
    print(f"dataset {pipe.workdir / 'dataset'}: {stats['trajectories']} trajectories from "
          f"{stats['videos']} videos, {stats['hours']:.4f} h, {stats['frames']} frames, "
          f"{stats['images']} images, {stats['fpv']} FPV")
    for key in ("speed_per_frame", "angular_speed_deg_per_frame", "max_speed_ratio", "ukf_score", "duration_s"):
        q = stats.get(key) or {}
        if q:
            print(f"  {key:<28} " + "  ".join(f"{k} {v:.3f}" for k, v in q.items()))
    if "motion_mean" in stats:
        cols = stats["motion_columns"]
        print("  motion mean " + " ".join(f"{c}={m:+.4f}" for c, m in zip(cols, stats["motion_mean"])))
        print("  motion std  " + " ".join(f"{c}={m:.4f}" for c, m in zip(cols, stats["motion_std"])))
