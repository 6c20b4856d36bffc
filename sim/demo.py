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
