"""Non-learned policies (``sim.policy.Policy``): the baselines every report compares against.

They look at nothing (no image, no depth): they show what the metrics give for a
perfectly smooth path that ignores the scene, so a learned policy's collision rate has
something to beat and its Δv/Δω a floor to compare with.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dataset.schema import MOTION_COLUMNS
from sim.policy import MOTIONS_PER_FRAME


@dataclass
class StraightPolicy:
    """Fly along the optical axis at a constant speed (normalised units per 15-fps step;
    1.0 is the dataset's mean speed: 7.5 m/s non-FPV, 15 m/s FPV)."""

    speed: float = 1.0

    def reset(self, observation: dict, fpv: bool | None = None) -> None:
        pass

    def select_action(self, observation: dict) -> np.ndarray:
        action = np.zeros((MOTIONS_PER_FRAME, 6))
        action[:, 2] = self.speed
        return action


@dataclass
class OrbitPolicy:
    """Circle a point ``radius`` units straight ahead of the start while looking at it:
    move sideways at ``speed`` and yaw about the camera's vertical (y, pointing down) at
    ``speed / radius`` rad per step. In metres (non-FPV) the default is a 20-m orbit at
    7.5 m/s. ``direction`` +1 circles to the left (the view turns right), −1 the other way."""

    radius: float = 40.0
    speed: float = 1.0
    direction: int = 1

    def reset(self, observation: dict, fpv: bool | None = None) -> None:
        pass

    def select_action(self, observation: dict) -> np.ndarray:
        action = np.zeros((MOTIONS_PER_FRAME, 6))
        action[:, 0] = -self.direction * self.speed
        action[:, 4] = self.direction * self.speed / self.radius
        return action


SYNTH_MEAN_MOTION = (-0.0363, -0.2096, 0.7912, -0.0004, 0.0010, 0.0004)
"""The mean local motion (``vx vy vz wx wy wz``, normalised units) of ``pipeline synth
--flights 200 --seed 0`` (reactive flights, 2026-12-17): what ``constant`` flies when
neither a learned policy's checkpoint nor a dataset's ``stats.json`` says otherwise. It
climbs atan(0.21 / 0.79) ≈ 15° above the optical axis: training cameras look down while
they fly level (docs/SIMULATOR.md)."""


@dataclass
class ConstantPolicy:
    """Fly the training set's mean motion every step, whatever the scene: the trivial
    predictor a learned policy must beat with its eyes (issue 19: the mean motion of
    cameras that look ≈ 25° down while flying level climbs away from everything). The
    motion is in the current camera's frame, so its mean rotation turns the path too."""

    motion: tuple = SYNTH_MEAN_MOTION

    def reset(self, observation: dict, fpv: bool | None = None) -> None:
        pass

    def select_action(self, observation: dict) -> np.ndarray:
        return np.tile(np.asarray(self.motion, float), (MOTIONS_PER_FRAME, 1))


def mean_motion_of(source: str) -> tuple[float, ...]:
    """The six mean motions of ``source``: a dataset's ``stats.json`` (or its folder), or six
    comma-separated numbers. A file without them is an error naming it and the field."""
    import json
    from pathlib import Path

    text = str(source)
    if text.count(",") == 5 and not Path(text).exists():
        try:
            return tuple(float(x) for x in text.split(","))
        except ValueError:
            raise ValueError(f"constant:{text}: six numbers (vx,vy,vz,wx,wy,wz) or a stats.json") from None
    path = Path(text)
    if path.is_dir():
        path = path / "stats.json"
    if not path.is_file():
        raise ValueError(f"constant: {path} is neither a stats.json nor a dataset folder holding one")
    stats = json.loads(path.read_text())
    mean = stats.get("motion_mean")
    if mean is None or len(mean) != 6:
        raise ValueError(f"{path}: field 'motion_mean' must hold the 6 mean motions {MOTION_COLUMNS}, got {mean!r}")
    columns = stats.get("motion_columns", list(MOTION_COLUMNS))
    if list(columns) != list(MOTION_COLUMNS):
        raise ValueError(f"{path}: field 'motion_columns' is {columns}, expected {list(MOTION_COLUMNS)}")
    return tuple(float(x) for x in mean)
