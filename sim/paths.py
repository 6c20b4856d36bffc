"""Smooth drone-like camera paths over a terrain, with poses in COLMAP convention."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.world import Terrain


def look_rotation(forward: np.ndarray, world_up=np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """Camera-to-world rotation whose columns are the camera's x (right), y (down), z (forward)."""
    f = forward / np.linalg.norm(forward)
    right = np.cross(f, world_up)
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    return np.stack([right, down, f], axis=1)


@dataclass
class Shot:
    kind: str  # "flyover" | "orbit" | "reveal"
    seconds: float
    palette: str
    origin: tuple[float, float] = (0.0, 0.0)
    heading_deg: float = 0.0
    speed_mps: float = 8.0
    altitude_m: float = 25.0


def shot_poses(shot: Shot, terrain: Terrain, fps: float):
    """Yield (camera-to-world R, centre) per frame of the shot."""
    n = max(1, int(round(shot.seconds * fps)))
    ox, oy = shot.origin
    heading = np.radians(shot.heading_deg)
    ground = float(terrain.height(np.array(ox), np.array(oy)))
    for i in range(n):
        t = i / fps
        s = t / max(shot.seconds, 1e-6)
        if shot.kind == "flyover":
            yaw = heading + 0.25 * np.sin(2 * np.pi * 0.05 * t)
            d = shot.speed_mps * t
            x = ox + d * np.cos(heading) + 6 * np.sin(0.3 * t)
            y = oy + d * np.sin(heading)
            z = ground + shot.altitude_m + 3 * np.sin(0.2 * t)
            forward = np.array([np.cos(yaw), np.sin(yaw), -0.35])
        elif shot.kind == "orbit":
            radius = 60.0
            ang = heading + shot.speed_mps / radius * t
            x, y = ox + radius * np.cos(ang), oy + radius * np.sin(ang)
            z = ground + shot.altitude_m + 15
            forward = np.array([ox - x, oy - y, ground - z])
        else:  # reveal: climb while pitching up
            x = ox + 0.5 * shot.speed_mps * t * np.cos(heading)
            y = oy + 0.5 * shot.speed_mps * t * np.sin(heading)
            z = ground + shot.altitude_m + 30 * s
            pitch = -0.9 + 0.6 * s
            forward = np.array([np.cos(heading), np.sin(heading), np.tan(pitch)])
        yield look_rotation(forward), np.array([x, y, z])
