"""Known corruptions of a camera path, for tests, calibration sets and benchmarks.

What a failed SfM looks like on a path: a run of frames registered in the wrong place (a
jump), or a stretch of jitter (noisy poses). Sizes are in units of the path's mean
per-frame displacement, so a corruption means the same on a slow and a fast clip.
"""
from __future__ import annotations

import numpy as np


def mean_step(positions: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(positions, axis=0), axis=1).mean())


def inject_jump(positions: np.ndarray, rng: np.random.Generator, size: float = 1.0,
                length: int | None = None) -> np.ndarray:
    """Shift a run of frames by ``size`` mean steps in a random direction."""
    out = np.array(positions, float)
    n = len(out)
    length = length or int(rng.integers(1, 6))
    start = int(rng.integers(2, n - length - 1))
    direction = rng.normal(size=3)
    out[start:start + length] += size * mean_step(positions) * direction / np.linalg.norm(direction)
    return out


def inject_noise(positions: np.ndarray, rng: np.random.Generator, sigma: float = 0.3,
                 length: int | None = None) -> np.ndarray:
    """Add Gaussian jitter of ``sigma`` mean steps to a burst of frames."""
    out = np.array(positions, float)
    n = len(out)
    length = length or int(rng.integers(5, 16))
    start = int(rng.integers(1, n - length))
    out[start:start + length] += sigma * mean_step(positions) * rng.normal(size=(length, 3))
    return out


def windows(times: np.ndarray, centers: np.ndarray, quats: np.ndarray, seconds: float = 10.0,
            fps: float = 15.0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Consecutive, non-overlapping windows of a long path, resampled to ``fps``."""
    from poses.path import resample

    ticks, c, q = resample(times, centers, quats, fps)
    n = int(round(seconds * fps))
    return [(c[i:i + n], q[i:i + n]) for i in range(0, len(ticks) - n + 1, n)]


def real_windows(folder, seconds: float = 10.0) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(name, centers, quats) windows of every TUM trajectory under ``folder``."""
    from pathlib import Path

    from poses.io import read_tum

    out = []
    for path in sorted(Path(folder).rglob("*.txt")):
        if path.name.startswith(("LICENSE", "SOURCE")):
            continue
        times, centers, quats = read_tum(path)
        for k, (c, q) in enumerate(windows(times, centers, quats, seconds)):
            out.append((f"{path.stem}#{k}", c, q))
    return out
