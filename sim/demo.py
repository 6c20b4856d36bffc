"""The built-in demo: render drone videos, serve them on 127.0.0.1, run the pipeline on them.

Everything happens offline: yt-dlp downloads the videos and their WebVTT captions from
HTML pages on a loopback server through its generic extractor, exactly as it would from a
real site. The ground-truth poses stay in ``<workdir>/groundtruth`` for the SfM stage.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

from sim.paths import Shot
from sim.video import Caption, DemoVideo, render_frames_noise, render_video, write_page

DEMO_VIDEOS = [
    DemoVideo(
        name="alpine-valley", title="Cinematic drone footage: alpine valley",
        shots=[Shot("flyover", 4.0, "meadow", origin=(-150, -100), heading_deg=30),
               Shot("orbit", 0.8, "desert", origin=(120, 80), heading_deg=0),
               Shot("reveal", 12.0, "alpine", origin=(40, -160), heading_deg=80)],
        captions=[Caption(0.0, 16.8, "[Music]"),
                  Caption(0.8, 3.2, "Welcome back to the channel, today we fly over the valley.")],
        seed=1),
    DemoVideo(
        name="coastline", title="Cinematic drone footage: coastline at noon",
        shots=[Shot("flyover", 3.0, "coast", origin=(0, 0), heading_deg=-40, speed_mps=10),
               Shot("orbit", 5.0, "meadow", origin=(-60, 140), heading_deg=90)],
        captions=[Caption(0.0, 8.0, "[Music]"), Caption(5.0, 6.0, "♪ ♪")], seed=2),
    DemoVideo(
        name="portrait-clip", title="Vertical drone reel",
        shots=[Shot("flyover", 2.0, "desert", origin=(50, 50))], width=144, height=256, seed=3),
    DemoVideo(
        name="airshow", title="Military drone strike compilation",
        shots=[Shot("flyover", 2.0, "alpine", origin=(0, 0))], width=256, height=144, seed=4),
]


DEMO_PORT = 18765


def build_demo_site(root: Path, videos=DEMO_VIDEOS, log=print) -> Path:
    """Render (once; cached by spec) the demo videos and their pages under ``root/site``."""
    site, truth = root / "site", root / "groundtruth"
    stamp = root / "site.spec.json"
    from sim.world import RENDER_VERSION
    spec = json.dumps([RENDER_VERSION] + [repr(v) for v in videos])
    if stamp.exists() and stamp.read_text() == spec:
        return site
    site.mkdir(parents=True, exist_ok=True)
    for video in videos:
        started = time.perf_counter()
        render_video(video, site, truth)
        write_page(site, video)
        log(f"rendered {video.name}: {sum(s.seconds for s in video.shots):.1f} s at "
            f"{video.width}x{video.height} in {time.perf_counter() - started:.1f} s")
    render_frames_noise(site / "broken.mp4")
    (site / "broken.html").write_text(
        '<!doctype html><html><head><title>Broken upload</title></head><body>'
        '<video><source src="broken.mp4" type="video/mp4"></video></body></html>')
    stamp.write_text(spec)
    return site


def print_sfm_accuracy(pipe, workdir: Path, site: Path) -> None:
    """Per SfM clip: registered frames and accuracy against the rendered ground truth."""
    import pyarrow.parquet as pq

    from manifests.hashing import sha256_file
    from stages.sfm import accuracy_against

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
        acc = accuracy_against(pq.read_table(row["trajectory_path"]), truth) if truth else None
        accuracy = (f"ATE {acc['ate_pct']:.3f} %, rotation error {acc['rot_err_deg']:.2f}°"
                    if acc else "no ground truth")
        print(f"  {row['clip_id']}: {row['registered']}/{row['reconstructed']} frames registered "
              f"({row['preset']}, {row['mapper']}), {accuracy}")


def run_demo(workdir: Path, workers: int = 2, executor: str = "local") -> int:
    from pipeline.config import RunConfig
    from pipeline.runner import Pipeline
    from sim.server import LoopbackServer
    from stages import default_stages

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
        from pipeline.cli import print_dataset_statistics
        print_dataset_statistics(pipe)
    w = config.workdir
    print(f"\nInspect: .venv/bin/pipeline status --workdir {w}\n"
          f"         .venv/bin/pipeline show normalize --workdir {w}\n"
          f"         .venv/bin/pipeline show sfm --json --workdir {w}\n"
          f"Training reads {w}/dataset/ (README: Final manifest).\n"
          f"Label:     .venv/bin/pipeline annotate --workdir {w}   (then open the printed URL; "
          f"labels go to {w}/labels.parquet)\n"
          f"Calibrate: .venv/bin/pipeline calibrate --labels {w}/labels.parquet --workdir {w}")
    return 0
