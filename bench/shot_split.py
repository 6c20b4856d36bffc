"""Shot-split throughput: ours against PySceneDetect's defaults on the same videos, one run.

References, measured here in the same run:
- ``scenedetect -i V detect-content list-scenes`` (the CLI with its defaults, subprocess,
  so it includes interpreter start-up, measured separately as ``scenedetect version``);
- ``scenedetect.detect(V, ContentDetector())``, the library's default path in-process.
Ours: ``stages.shot_split.detect_shots`` (PyAV threaded decode, same detector). The cuts
must be the same. Writes bench/results/shot_split.json. Target: ≥ 2× faster.
"""
from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from stages.shot_split import detect_shots  # noqa: E402

VIDEOS = [ROOT.parent / "shared" / "data" / "shots" / n for n in ("testvideo.mp4", "goldeneye-vfr-drop3.mp4")]


def best_of(n, fn):
    times, value = [], None
    for _ in range(n):
        started = time.perf_counter()
        value = fn()
        times.append(time.perf_counter() - started)
    return min(times), value


def cli_cuts(stdout: str) -> list[float]:
    match = re.search(r"Comma-separated timecode list:\s*\n\s*(\S*)", stdout)
    if not match or not match.group(1):
        return []
    out = []
    for tc in match.group(1).split(","):
        h, m, s = tc.split(":")
        out.append(round(int(h) * 3600 + int(m) * 60 + float(s), 3))
    return out


def batch_throughput(exe: str, video: Path, copies: int) -> dict:
    """What a user gets on a folder of videos: the pipeline stage on all cores against the
    CLI run once per video."""
    import tempfile

    from pipeline.config import RunConfig
    from pipeline.runner import Pipeline
    from stages import default_stages

    with tempfile.TemporaryDirectory() as tmp:
        paths = []
        for i in range(copies):
            dst = Path(tmp) / f"v{i}.mp4"
            shutil.copy(video, dst)
            paths.append(str(dst))
        pipe = Pipeline(default_stages(), RunConfig(workdir=f"{tmp}/w", sources=paths, workers=2))
        pipe.run(until="scrape", progress=False, log=lambda *a: None)
        started = time.perf_counter()
        pipe.run(until="shot-split", progress=False, log=lambda *a: None)
        stage_s = time.perf_counter() - started
        started = time.perf_counter()
        for path in paths:
            subprocess.run([exe, "-i", path, "detect-content", "list-scenes", "-n", "-q"], capture_output=True)
        cli_s = time.perf_counter() - started
    return {"videos": copies, "workers": 2, "stage_s": round(stage_s, 3), "cli_s": round(cli_s, 3),
            "ratio": round(cli_s / stage_s, 2)}


def main() -> int:
    from scenedetect import ContentDetector, detect

    exe = shutil.which("scenedetect") or str(Path(sys.executable).with_name("scenedetect"))
    startup, _ = best_of(3, lambda: subprocess.run([exe, "version"], capture_output=True))
    results = []
    for video in VIDEOS:
        if not video.exists():
            print(f"skip {video}: not found")
            continue
        ours_s, shots = best_of(3, lambda: detect_shots(str(video)))
        ours = [round(c, 3) for c in shots.cuts_s]
        lib_s, scenes = best_of(3, lambda: detect(str(video), ContentDetector()))
        lib = [round(s[0].seconds, 3) for s in scenes[1:]]
        cli_s, proc = best_of(3, lambda: subprocess.run(
            [exe, "-i", str(video), "detect-content", "list-scenes", "-n", "-q"],
            capture_output=True, text=True))
        proc = subprocess.run([exe, "-i", str(video), "detect-content", "list-scenes", "-n"],
                              capture_output=True, text=True)
        cli = cli_cuts(proc.stdout + proc.stderr)
        frames = len(shots.pts_s)
        row = {"video": video.name, "frames": frames,
               "ours_s": round(ours_s, 3), "ours_fps": round(frames / ours_s, 1),
               "library_default_s": round(lib_s, 3), "cli_default_s": round(cli_s, 3),
               "cli_startup_s": round(startup, 3),
               "ratio_vs_library": round(lib_s / ours_s, 2), "ratio_vs_cli": round(cli_s / ours_s, 2),
               "cuts_ours": ours, "cuts_library": lib, "cuts_cli": cli,
               "same_cuts": ours == lib and (not cli or ours == cli)}
        results.append(row)
        print(f"{video.name}: ours {ours_s:.2f} s ({row['ours_fps']} fps) | library {lib_s:.2f} s "
              f"→ {row['ratio_vs_library']}x | CLI {cli_s:.2f} s (start-up {startup:.2f} s) "
              f"→ {row['ratio_vs_cli']}x | same cuts: {row['same_cuts']}")
    batch = batch_throughput(exe, VIDEOS[0], copies=4)
    print(f"batch of {batch['videos']} videos: shot-split stage ({batch['workers']} workers) "
          f"{batch['stage_s']:.2f} s vs CLI one video after another {batch['cli_s']:.2f} s "
          f"→ {batch['ratio']}x")
    out = ROOT / "bench" / "results" / "shot_split.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"target_ratio": 2.0, "videos": results, "batch": batch}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
