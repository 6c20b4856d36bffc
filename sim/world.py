"""A textured heightfield terrain and an Embree ray-cast renderer (numpy shading).

SIFT needs fine texture that never repeats, so colour is evaluated per pixel at the hit
point (several octaves of value noise over world x, y), not per vertex.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RENDER_VERSION = 3
"""Bump when the renderer's output changes: cached demo videos are then rendered again."""

PALETTES = {
    # low, high, rock, sky-horizon, sky-zenith (RGB 0..1)
    "meadow": ([0.20, 0.42, 0.12], [0.45, 0.55, 0.25], [0.45, 0.42, 0.38], [0.80, 0.88, 0.98], [0.35, 0.55, 0.90]),
    "desert": ([0.80, 0.62, 0.38], [0.70, 0.45, 0.25], [0.55, 0.35, 0.22], [0.98, 0.90, 0.75], [0.55, 0.70, 0.95]),
    "alpine": ([0.30, 0.33, 0.30], [0.72, 0.74, 0.78], [0.40, 0.40, 0.44], [0.85, 0.90, 0.95], [0.25, 0.40, 0.75]),
    "coast": ([0.85, 0.80, 0.60], [0.25, 0.50, 0.20], [0.50, 0.48, 0.45], [0.90, 0.95, 1.00], [0.30, 0.60, 0.95]),
}


def _hash2(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    h = (ix.astype(np.int64) * 374761393 + iy.astype(np.int64) * 668265263 + seed * 2147483647) & 0xFFFFFFFF
    h = ((h ^ (h >> 13)) * 1274126177) & 0xFFFFFFFF
    return ((h ^ (h >> 16)) & 0xFFFFFF) / float(0xFFFFFF)


def value_noise(x: np.ndarray, y: np.ndarray, seed: int = 0) -> np.ndarray:
    ix, iy = np.floor(x), np.floor(y)
    fx, fy = x - ix, y - iy
    sx, sy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    n00, n10 = _hash2(ix, iy, seed), _hash2(ix + 1, iy, seed)
    n01, n11 = _hash2(ix, iy + 1, seed), _hash2(ix + 1, iy + 1, seed)
    return (n00 * (1 - sx) + n10 * sx) * (1 - sy) + (n01 * (1 - sx) + n11 * sx) * sy


def fbm(x: np.ndarray, y: np.ndarray, octaves: int, base_freq: float, seed: int = 0) -> np.ndarray:
    total, amp, norm, freq = 0.0, 1.0, 0.0, base_freq
    for octave in range(octaves):
        total = total + amp * value_noise(x * freq, y * freq, seed + 17 * octave)
        norm += amp
        amp *= 0.5
        freq *= 2.03  # not 2: octaves must not line up into a visible grid
    return total / norm


@dataclass
class Terrain:
    size_m: float = 600.0
    cells: int = 240
    relief_m: float = 60.0
    seed: int = 0

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        h = fbm(np.asarray(x) / self.size_m, np.asarray(y) / self.size_m, 5, 3.0, self.seed)
        return self.relief_m * (h - 0.5) * 2.0

    def triangles(self) -> np.ndarray:
        g = np.linspace(-self.size_m / 2, self.size_m / 2, self.cells + 1)
        xx, yy = np.meshgrid(g, g, indexing="xy")
        zz = self.height(xx, yy)
        v = np.stack([xx, yy, zz], axis=-1)
        a, b, c, d = v[:-1, :-1], v[:-1, 1:], v[1:, :-1], v[1:, 1:]
        tris = np.concatenate([np.stack([a, b, d], -2).reshape(-1, 3, 3),
                               np.stack([a, d, c], -2).reshape(-1, 3, 3)])
        return tris.astype(np.float32)


@dataclass
class Camera:
    width: int = 400
    height: int = 225
    hfov_deg: float = 70.0

    @property
    def focal(self) -> float:
        return self.width / (2 * np.tan(np.radians(self.hfov_deg) / 2))

    def K(self) -> np.ndarray:
        return np.array([[self.focal, 0, self.width / 2], [0, self.focal, self.height / 2], [0, 0, 1]])

    def rays_cam(self) -> np.ndarray:
        u, v = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        d = np.stack([(u - self.width / 2) / self.focal, (v - self.height / 2) / self.focal,
                      np.ones_like(u)], -1).reshape(-1, 3)
        return d / np.linalg.norm(d, axis=1, keepdims=True)


class Renderer:
    """Renders RGB uint8 frames of a terrain from camera-to-world poses (OpenCV camera axes:
    x right, y down, z forward)."""

    def __init__(self, terrain: Terrain, camera: Camera):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.terrain, self.camera = terrain, camera
        self.scene = rtcore_scene.EmbreeScene()
        TriangleMesh(self.scene, terrain.triangles())
        self._rays = camera.rays_cam().astype(np.float32)
        self._sun = np.array([0.4, -0.3, 0.85]) / np.linalg.norm([0.4, -0.3, 0.85])

    def render(self, R_cw: np.ndarray, center: np.ndarray, palette: str = "meadow") -> np.ndarray:
        low, high, rock, horizon, zenith = (np.asarray(c) for c in PALETTES[palette])
        dirs = (self._rays @ R_cw.T).astype(np.float32)
        origins = np.broadcast_to(center.astype(np.float32), dirs.shape).copy()
        hit = self.scene.run(origins, dirs, output=1)
        hit_mask = hit["primID"] >= 0
        image = np.empty((len(dirs), 3))
        # Sky: a gradient with soft clouds, so horizon views still carry some texture.
        sky = ~hit_mask
        d = dirs[sky]
        up = np.clip(d[:, 2], 0, 1)[:, None]
        lift = np.abs(d[:, 2]) + 0.3
        clouds = fbm(d[:, 0] / lift * 3, d[:, 1] / lift * 3, 3, 1.0, 99)
        image[sky] = horizon * (1 - up) + zenith * up + 0.15 * (clouds[:, None] - 0.5)
        if hit_mask.any():
            t = hit["tfar"][hit_mask][:, None]
            p = origins[hit_mask] + dirs[hit_mask] * t
            n = hit["Ng"][hit_mask]
            n = n / (np.linalg.norm(n, axis=1, keepdims=True) + 1e-9)
            n *= np.sign(n[:, 2:3] + 1e-9)
            x, y, z = p[:, 0], p[:, 1], p[:, 2]
            fine = fbm(x, y, 6, 0.35, 5)  # metre-scale detail: what SIFT locks on to
            coarse = fbm(x, y, 3, 0.02, 11)
            elev = np.clip((z / self.terrain.relief_m + 1) / 2 + 0.25 * (coarse - 0.5), 0, 1)[:, None]
            slope = np.clip(1 - n[:, 2:3], 0, 1)
            albedo = low * (1 - elev) + high * elev
            albedo = albedo * (1 - np.clip(slope * 3, 0, 1)) + rock * np.clip(slope * 3, 0, 1)
            albedo = albedo * (0.55 + 0.9 * fine[:, None]) * (0.8 + 0.4 * coarse[:, None])
            shade = 0.35 + 0.65 * np.clip(n @ self._sun, 0, 1)[:, None]
            haze = 1 - np.exp(-t / 900.0)
            image[hit_mask] = albedo * shade * (1 - haze) + horizon * haze
        frame = np.clip(image * 255, 0, 255).astype(np.uint8)
        return frame.reshape(self.camera.height, self.camera.width, 3)
