"""``pipeline synth --via-pipeline``: synthetic flights as videos, through the real stages.

    pipeline synth --via-pipeline --flights N --workdir W [--video-size 720x1280] [--video-fps 30]

The plain ``pipeline synth`` writes each flight's ground-truth poses straight into the
final manifest. Here every flight (the same flights, for the same arguments) is rendered
as an H.264 mp4 instead and sent through scrape → shot-split → caption-filter → sfm →
ukf-score → ukf-threshold → normalize as local video files, exactly as a user's own
footage would go. So the poses in ``W/dataset`` carry what the real pipeline puts into
them (COLMAP's drift and noise, the fast preset's interpolated frames, the UKF filter's
verdicts), and, because the truth is known, how far they are from it is measured:

    W/videos/<flight>.mp4              the rendered flights (the pipeline's sources)
    W/synth_truth/<flight>.json|.tum   ground truth of every video frame (world metres)
    W/synth_truth/tum/<traj id>.txt    the truth of each dataset trajectory, normalised as
                                       the dataset is (first frame at the origin, mean
                                       speed 1 per frame): compare with dataset/tum/<id>.txt
    W/pipeline/                        the pipeline's workdir (``pipeline status --workdir W/pipeline``)
    W/dataset/                         the final manifest of the ok rows, ``source = "synthetic-sfm"``
    W/synth_report.json                per flight: each clip's fate at every stage, the sfm
                                       path's ATE against the truth after Sim(3) alignment,
                                       and the dataset trajectory's

The stages are imported here, in ``app/``: ``sim/`` renders and knows nothing of them.
"""
from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dataset.export import export_dataset, ok_rows
from manifests.store import atomic_write_bytes
from pipeline.config import RunConfig
from pipeline.runner import Pipeline
from poses.align import trajectory_error
from poses.io import write_tum
from poses.path import interpolate, relative_to_first
from poses.quaternion import from_matrix, to_matrix
from sim.synth import SynthConfig, render_flight_videos
from sim.video import accuracy_against

SOURCE = "synthetic-sfm"
"""``trajectories.parquet`` ``source`` of these flights: synthetic footage, SfM poses."""
STAGE_ORDER = ("scrape", "shot-split", "caption-filter", "sfm", "ukf-score", "ukf-threshold", "normalize")


def _why(row: dict) -> str | None:
    if row["status"] == "ok":
        return None
    if row["status"] == "pending":
        return "not run for the current stage params (run the command again)"
    if row["status"] == "dropped":
        return row["reason"]
    return f"{row['error_class']}: {row['error_message']}"


def truth_poses(truth: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(times, centres, camera→world quats) of every video frame of a flight's truth."""
    times = np.array([f["t"] for f in truth["frames"]], float)
    centers = np.array([f["center"] for f in truth["frames"]], float)
    R_cw = to_matrix(np.array([f["qvec"] for f in truth["frames"]], float)).transpose(0, 2, 1)
    return times, centers, from_matrix(R_cw)


def dataset_accuracy(frames_path: str, truth: dict) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray]:
    """ATE of a normalize row's path (what the dataset holds) against the truth at the same
    video times, after Sim(3) alignment (the dataset's units are normalised, not metres).
    Returns the error and the truth (times from the trajectory start, centres, quats)."""
    frames = pq.read_table(frames_path).sort_by("frame")
    video_t = frames["video_time_s"].to_numpy()
    positions = np.stack([frames[c].to_numpy() for c in "xyz"], 1)
    quats = np.stack([frames[c].to_numpy() for c in ("qw", "qx", "qy", "qz")], 1)
    times, centers, truth_q = truth_poses(truth)
    if video_t[0] < times[0] - 1e-6 or video_t[-1] > times[-1] + 1e-6:
        raise ValueError(f"{frames_path}: video times {video_t[0]:.3f}–{video_t[-1]:.3f} s outside the truth's "
                         f"{times[0]:.3f}–{times[-1]:.3f} s")
    gt_c, gt_q = interpolate(times, centers, truth_q, video_t)
    error = trajectory_error(positions, to_matrix(quats), gt_c, to_matrix(gt_q))
    return error, frames["t"].to_numpy(), gt_c, gt_q


def _accuracy_fields(error: dict, prefix: str) -> dict:
    return {f"{prefix}ate_pct": error["ate_pct"], f"{prefix}ate_rmse": error["ate_rmse"],
            f"{prefix}rot_err_deg": error["rot_err_deg"]}


def trace_flights(flights: list[dict], views: dict[str, pa.Table], workdir: Path) -> list[dict]:
    """Per flight: its clips, each clip's status at the last stage it reached, the sfm
    path's accuracy against the truth (ATE in metres and % of path length, after Sim(3)
    alignment; also for a dropped "suspect" reconstruction, which keeps its path), and
    for a trajectory in the dataset the same for its normalised path. Writes the truth of
    each dataset trajectory, normalised like it, to ``W/synth_truth/tum/<id>.txt``."""
    by_source = {r["source"]: r for r in views["scrape"].to_pylist()}
    clips_of: dict[str, list[dict]] = {}
    for r in views["shot-split"].to_pylist():
        clips_of.setdefault(r["video_id"], []).append(r)
    by_clip = {name: {(r["video_id"], r["clip_id"]): r for r in views[name].to_pylist()}
               for name in STAGE_ORDER[2:] if name in views}
    tum_dir = workdir / "synth_truth" / "tum"
    out = []
    for flight in flights:
        truth = json.loads(Path(flight["truth_path"]).read_text())
        record = {k: flight[k] for k in ("name", "scene", "index", "type", "fpv")}
        record.update(video=os.path.relpath(flight["video_path"], workdir),
                      truth=os.path.relpath(flight["truth_path"], workdir),
                      seconds=truth["frames"][-1]["t"], clips=[])
        scrape = by_source.get(flight["video_path"])
        if scrape is None:
            record.update(status="missing", why="no scrape row for this video")
            out.append(record)
            continue
        if scrape["status"] != "ok":
            record.update(status=scrape["status"], why=f"scrape: {_why(scrape)}")
            out.append(record)
            continue
        video_id = scrape["video_id"]
        for clip in clips_of.get(video_id, []):
            entry = {"clip_id": clip["clip_id"], "start_s": clip.get("start_s"), "end_s": clip.get("end_s")}
            last = ("shot-split", clip)
            for name, rows in by_clip.items():  # down the stages while the clip stays ok
                if last[1]["status"] != "ok":
                    break
                row = rows.get((video_id, clip["clip_id"]))
                if row is None:  # ok upstream, no row here for the current params: not run
                    last = (name, {"status": "pending", "reason": None, "error_class": None})
                    break
                last = (name, row)
                if name == "sfm":
                    entry.update(registered=row.get("registered"), reconstructed=row.get("reconstructed"),
                                 mapper=row.get("mapper"))
                    path = row.get("trajectory_path")  # a dropped "suspect" reconstruction keeps its path
                    if path and Path(path).is_file():
                        entry.update(_accuracy_fields(accuracy_against(path, truth), "sfm_"))
                if name == "ukf-score":
                    entry["ukf_score"] = row.get("ukf_score")
            stage, row = last
            entry.update(stage=stage, status=row["status"], why=_why(row))
            if stage == "normalize" and row["status"] == "ok":
                error, t, gt_c, gt_q = dataset_accuracy(row["frames_path"], truth)
                entry.update(trajectory_id=row["trajectory_id"], **_accuracy_fields(error, "dataset_"))
                positions, rel_q = relative_to_first(gt_c, gt_q)
                positions = positions / np.linalg.norm(np.diff(gt_c, axis=0), axis=1).mean()
                tum_dir.mkdir(parents=True, exist_ok=True)
                write_tum(tum_dir / f"{row['trajectory_id']}.txt", t, positions, rel_q,
                          f"ground truth of {flight['name']} over this trajectory's frames, normalised "
                          "like the dataset: first frame at the origin, mean speed 1/frame")
            record["clips"].append(entry)
        in_dataset = [c for c in record["clips"] if c.get("trajectory_id")]
        fates = {c["status"] for c in record["clips"]}
        record["status"] = ("ok" if in_dataset else "failed" if fates == {"failed"}
                            else "pending" if "pending" in fates else "dropped")
        record["why"] = None if in_dataset else "; ".join(
            f"{c['clip_id']} at {c['stage']}: {c['why']}" for c in record["clips"]) or "no clips"
        out.append(record)
    return out


def export_synthetic(view: pa.Table, pipeline_workdir: Path, workdir: Path, log=print) -> Path:
    """``W/dataset`` from the pipeline's normalize rows with ``source = "synthetic-sfm"``.
    Its images are hard links into ``W/media/images`` of the pipeline's own (the export
    links them from ``W/media``); the pipeline's own export stays in ``W/pipeline/dataset``."""
    ok = ok_rows(view)
    for frames_path in ok["frames_path"].to_pylist():
        for rel in pq.read_table(frames_path, columns=["image_path"])["image_path"].to_pylist():
            if not rel:
                continue
            src, dst = pipeline_workdir / "media" / rel, workdir / "media" / rel
            if not dst.exists():
                dst.parent.mkdir(parents=True, exist_ok=True)
                try:
                    os.link(src, dst)
                except OSError:
                    shutil.copyfile(src, dst)
    source = pa.array([SOURCE] * ok.num_rows, pa.string())
    ok = (ok.set_column(ok.column_names.index("source"), "source", source) if "source" in ok.column_names
          else ok.append_column("source", source))
    return export_dataset(ok, workdir, log=log)


def _summary(records: list[dict]) -> dict:
    clips = [c for r in records for c in r["clips"]]

    def stats(key):
        values = [c[key] for c in clips if c.get(key) is not None and np.isfinite(c[key])]
        if not values:
            return None
        return {"n": len(values), "median": float(np.median(values)), "max": float(np.max(values)),
                "mean": float(np.mean(values))}

    return {"flights": len(records), "flights_in_dataset": sum(r["status"] == "ok" for r in records),
            "clips": len(clips), "trajectories": sum(bool(c.get("trajectory_id")) for c in clips),
            "sfm_ate_pct": stats("sfm_ate_pct"), "sfm_ate_rmse_m": stats("sfm_ate_rmse"),
            "sfm_rot_err_deg": stats("sfm_rot_err_deg"), "dataset_ate_pct": stats("dataset_ate_pct")}


def synthesize_via_pipeline(workdir: str | Path, config: SynthConfig, stages: dict | None = None,
                            executor: str = "local", scheduler: str | None = None,
                            progress: bool = True, log=print) -> dict:
    """Render the flights as videos, run every stage on them in ``W/pipeline``, export
    ``W/dataset`` with ``source = "synthetic-sfm"`` and write ``W/synth_report.json``
    (returned). ``stages``: per-stage param overrides, as ``RunConfig.stages``."""
    from stages import default_stages

    workdir = Path(workdir).resolve()
    started = time.perf_counter()
    flights = render_flight_videos(workdir, config, progress=progress, log=log)
    render_s = time.perf_counter() - started
    pipeline_workdir = workdir / "pipeline"
    run = RunConfig(workdir=str(pipeline_workdir), sources=[f["video_path"] for f in flights],
                    workers=config.jobs, executor=executor, scheduler=scheduler, stages=dict(stages or {}))
    pipe = Pipeline(default_stages(), run)
    pipe.run(progress=progress, log=log)
    pipe.remember()
    pipeline_s = time.perf_counter() - started - render_s
    views = {plan.stage.name: plan.view for plan in pipe.walk()}
    records = trace_flights(flights, views, workdir)
    link = export_synthetic(views["normalize"], pipeline_workdir, workdir, log=log)
    report = {"source": SOURCE, "pipeline_workdir": str(pipeline_workdir), "dataset": str(link),
              "video_resolution": config.video_resolution, "video_fps": config.video_fps,
              "stages": run.stages, "summary": _summary(records),
              "timing": {"render_s": render_s, "pipeline_s": pipeline_s,
                         "total_s": time.perf_counter() - started},
              "flights": records}
    atomic_write_bytes(workdir / "synth_report.json", json.dumps(report, indent=1, default=float).encode())
    log("\nSfM against ground truth (ATE after Sim(3) alignment, % of path length and metres):")
    for r in records:
        if not r["clips"]:
            log(f"  {r['name']}: {r['status']} {r['why']}")
        for c in r["clips"]:
            acc = (f"sfm ATE {c['sfm_ate_pct']:.3f} % ({c['sfm_ate_rmse']:.3f} m), rotation {c['sfm_rot_err_deg']:.2f}°"
                   if "sfm_ate_pct" in c else "no sfm path")
            fate = (f"in the dataset (its ATE {c['dataset_ate_pct']:.3f} %)" if c.get("trajectory_id")
                    else f"{c['status']} at {c['stage']}: {c['why']}")
            log(f"  {r['name']} {c['clip_id'].rsplit('/', 1)[-1]}: {acc}; {fate}")
    s = report["summary"]
    ate = s["sfm_ate_pct"]
    log(f"synth --via-pipeline: {s['flights_in_dataset']}/{s['flights']} flights, {s['trajectories']} trajectories "
        f"in {link}" + (f"; sfm ATE median {ate['median']:.3f} %, max {ate['max']:.3f} %" if ate else "")
        + f"; report {workdir / 'synth_report.json'}; pipeline workdir {pipeline_workdir}")
    return report
