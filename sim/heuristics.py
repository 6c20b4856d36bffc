"""Non-learned policies (``sim.policy.Policy``): the baselines every report compares against.

They look at nothing (no image, no depth): they show what the metrics give for a
perfectly smooth path that ignores the scene, so a learned policy's collision rate has
something to beat and its Δv/Δω a floor to compare with.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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
