"""``pipeline demo``: render the demo drone videos (``sim.demo``), serve them on
127.0.0.1, run every stage on them and print what each stage made of them."""
from __future__ import annotations

import json
from pathlib import Path

from app.report import print_dataset_statistics
from pipeline.config import RunConfig
from pipeline.runner import Pipeline
from sim.demo import DEMO_PORT, DEMO_VIDEOS, build_demo_site
from sim.server import LoopbackServer
from sim.video import accuracy_against
from stages import default_stages


def print_sfm_accuracy(pipe, workdir: Path, site: Path) -> None:
    """Per SfM clip: registered frames and accuracy against the rendered ground truth."""
    from manifests.hashing import sha256_file

    truths = {}
    for video in DEMO_VIDEOS:
        mp4 = site / f"{video.name}.mp4"
        if mp4.exists():
            truths[sha256_file(mp4)] = json.loads((workdir / "groundtruth" / f"{video.name}.json").read_text())
    print("\nSfM against ground truth (ATE after Sim(3) alignment, % of path length):")
    for row in pipe.current_view("sfm").to_pylist():
        if row["status"] != "ok":
            print(f"  {row['clip_id']}: {row['status']} {row['error_class']}: {row['error_message']}")
            continue
        truth = truths.get(row["video_sha256"])
        acc = accuracy_against(row["trajectory_path"], truth) if truth else None
        accuracy = (f"ATE {acc['ate_pct']:.3f} %, rotation error {acc['rot_err_deg']:.2f}°"
                    if acc else "no ground truth")
        print(f"  {row['clip_id']}: {row['registered']}/{row['reconstructed']} frames registered "
              f"({row['preset']}, {row['mapper']}), {accuracy}")


def run_demo(workdir: Path, workers: int = 2, executor: str = "local") -> int:

    workdir = Path(workdir)
    stamp = workdir / "site.spec.json"
    before = stamp.read_text() if stamp.exists() else None
    site = build_demo_site(workdir)
    if before is not None and stamp.read_text() != before:
        # New videos at the same URLs: yt-dlp's cached downloads are stale, start over.
        import shutil
        shutil.rmtree(workdir / "work", ignore_errors=True)
    try:  # a fixed port keeps source URLs, hence cached downloads, stable across demo runs
        server = LoopbackServer(site, port=DEMO_PORT)
    except OSError:
        server = LoopbackServer(site)
    with server as url:
        pages = [f"{url}/{v.name}.html" for v in DEMO_VIDEOS] + [f"{url}/broken.html", f"{url}/missing.html"]
        config = RunConfig(workdir=str(workdir / "work"), sources=pages, workers=workers,
                           executor=executor, retry_backoff_s=0.5, max_attempts=2)
        print(f"demo: serving {len(pages)} pages on {url}")
        pipe = Pipeline(default_stages(), config)
        pipe.run(progress=True)
        pipe.remember()
        print()
        for stage in pipe.stages:
            view = pipe.current_view(stage.name)
            for row in view.to_pylist():
                what = row.get("clip_id") or row.get("video_id") or row.get("source")
                why = row["reason"] or (f"{row['error_class']}: {row['error_message']}" if row["error_class"] else "")
                print(f"  {stage.name:<15} {row['status']:<8} {what}  {why[:110]}")
        print_sfm_accuracy(pipe, workdir, site)
        print("\nFinal manifest (ukf-threshold → normalize):")
        for row in pipe.current_view("ukf-threshold").to_pylist():
            score = f"{row['ukf_score']:.3f}" if row["ukf_score"] is not None else "-"
            print(f"  {row['clip_id']}: UKF score {score} → {row['status']} {row['reason'] or ''}")
        print_dataset_statistics(pipe)
    train_and_fly(workdir / "work" / "dataset", workdir / "runs")
    w = config.workdir
    print(f"\nInspect: .venv/bin/pipeline status --workdir {w}\n"
          f"         .venv/bin/pipeline show normalize --workdir {w}\n"
          f"         .venv/bin/pipeline show sfm --json --workdir {w}\n"
          f"Training reads {w}/dataset/ (README: Final manifest).\n"
          f"Label:     .venv/bin/pipeline annotate --workdir {w}   (then open the printed URL; "
          f"labels go to {w}/labels.parquet)\n"
          f"Calibrate: .venv/bin/pipeline calibrate --labels {w}/labels.parquet --workdir {w}")
    return 0


def train_and_fly(dataset: Path, runs: Path, steps: int = 60) -> Path:
    """The demo's model: a tiny DVGFormer (2 layers, small random backbones: no pretrained
    weights here) trained for a few steps on the demo's final manifest, then flown in the
    simulator from the same starts as the straight and orbit heuristics. A smoke run of
    the whole chain, not a model worth its numbers."""
    from functools import partial

    from sim.evaluate import EvalConfig, register_policy
    from sim.scenes import SceneConfig
    from train.trainer import Trainer, load_config

    from app.sim_commands import checkpoint_motion_mean, evaluate_into, learned_factory

    settings = {"model": "dvgformer", "backbones": "tiny", "batch_size": 2, "grad_accum": 1,
                "max_steps": steps, "lr": 1e-3, "progress": "false", "log_every": 10,
                "eval_every": 1000, "checkpoint_every": 1000, "data.val_fraction": 0.0,
                "dvgformer.hidden_size": 64, "dvgformer.n_layer": 2, "dvgformer.n_head": 2}
    print(f"\nTraining a tiny DVGFormer on {dataset} ({steps} steps)")
    # force: each demo trains its smoke model afresh over the last one
    Trainer(dataset, runs / "dvgformer", load_config(None, [f"{k}={v}" for k, v in settings.items()]),
            log=lambda *a: None, force=True).run()
    checkpoint = runs / "dvgformer" / "checkpoint"
    register_policy("dvgformer", partial(learned_factory, "dvgformer"), motion_mean=checkpoint_motion_mean)
    config = EvalConfig(scenes=2, starts=1, seconds=4.0, kinds=("plain", "city"), resolution="168x294",
                        jobs=1, bootstrap=200, scene=SceneConfig(size_m=240.0))
    out = runs / "evaluate"
    report = evaluate_into(out, [f"dvgformer:{checkpoint}", "straight", "orbit"], config, progress=False,
                           command="pipeline demo")
    print("Closed-loop evaluation (2 scenes, 4-s flights; docs/SIMULATOR.md):")
    for spec, stats in report["summary"]["policies"].items():
        name = spec.split(":")[0]
        print(f"  {name:<10} collision {stats['collided']['mean']:5.1f} %  over {stats['episodes']} episodes")
    print(f"report: {out / 'report.md'}")
    return out / "report.md"

