"""What the simulator asks of a policy (LeRobot style): any object with these two methods.

Learned policies (``train/``) and the heuristics in ``sim`` implement it without importing
each other; ``app`` wires them together.

Observation (a dict, every 3-fps frame, i.e. every 5 steps at 15 fps):

- ``image``: (H, W, 3) uint8 RGB; ``depth``: (H, W) float32, metres along the optical axis;
- ``position``: (3,) camera centre and ``quat``: (4,) camera→world (w, x, y, z), both
  relative to the episode's first pose in the SPEC's convention (``poses.path``);
- ``step``: 15-fps steps since ``reset``; ``fpv``: whether the drone flies FPV.

Action: (5, 6) float, the next five local motions ``(vx, vy, vz, wx, wy, wz)`` in the
current camera's frame (``poses.path.motions``), in normalised units: the environment
scales translations by metres per unit (FPV 1.0, non-FPV 0.5) and applies one per step.
"""
from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from dataset.schema import MOTIONS_PER_IMAGE

MOTIONS_PER_FRAME = MOTIONS_PER_IMAGE
"""15-fps motions per 3-fps image."""


@runtime_checkable
class Policy(Protocol):
    def reset(self, observation: dict, fpv: bool | None = None) -> None:
        """Start an episode at this first observation."""

    def select_action(self, observation: dict) -> np.ndarray:
        """(5, 6) local motions for the next five 15-fps steps."""
