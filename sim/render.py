"""RGB and depth of a ``sim.scenes.Scene`` by Embree ray casting (CPU, one core, no GPU).

Why Embree and not OpenGL or Blender: ``embreex`` installs from PyPI, runs headless, gives
the same pixels on every run (up to rare ray ties: see sim/stress.py) and exact depth, and the same BVH answers the spawn and
clearance rays (SIM-NOTES: 24–27 ms per 225×400 frame on a 211k-triangle scene; Cycles
takes 0.2–0.9 s per frame). Blender stays the optional high-fidelity path.

Shading is cheap on purpose: lighting (sun, ambient, cast shadows by one Embree ray per
vertex) is baked into per-vertex colours once per scene; per pixel there is only a
barycentric colour lookup, a little value-noise texture (so image features have something
to hold on to), window grids on facades, a sky reflection on water, and distance haze.

Cameras follow OpenCV axes (x right, y down, z forward); a pose is a camera→world
rotation ``R_cw`` (columns: the camera axes in the world) and a centre. Depth is metres
along the optical axis (``t · cos`` of the ray to the axis), ``far_m`` where a ray
hits nothing.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.scenes import BUILDING, WATER, Scene
from sim.world import Camera, fbm, value_noise

RESOLUTIONS = {"168x294": (168, 294), "225x400": (225, 400)}
"""(height, width): the authors' release renders 168×294, the paper 225×400."""
SENSOR_WIDTH_MM = 36.0
FOCAL_MM = {True: 12.0, False: 24.0}
"""The release's lenses on a 36-mm sensor: 12 mm for FPV, 24 mm otherwise."""


def hfov_deg(fpv: bool) -> float:
    """Horizontal field of view of the release's FPV (112.6°) or non-FPV (73.7°) lens."""
    return float(np.degrees(2 * np.arctan(SENSOR_WIDTH_MM / 2 / FOCAL_MM[bool(fpv)])))


def parse_resolution(resolution) -> tuple[int, int]:
    """``"225x400"`` or ``(225, 400)`` → (height, width)."""
    if isinstance(resolution, str):
        if resolution in RESOLUTIONS:
            return RESOLUTIONS[resolution]
        h, _, w = resolution.lower().partition("x")
        return int(h), int(w)
    h, w = resolution
    return int(h), int(w)


def make_camera(resolution="168x294", fpv: bool = False, hfov: float | None = None) -> Camera:
    """The simulator's camera (``sim.world.Camera``) at a resolution, with the release's lens."""
    h, w = parse_resolution(resolution)
    return Camera(width=w, height=h, hfov_deg=hfov if hfov is not None else hfov_deg(fpv))


@dataclass
class ShadingConfig:
    """Lighting and per-pixel detail. Changing a field changes pixels (bump RENDER_VERSION)."""

    sun: tuple = (0.4, -0.3, 0.85)
    """Direction towards the sun (normalised on use)."""
    ambient: float = 0.38
    """Light on surfaces the sun does not reach."""
    shadows: bool = True
    """Bake cast shadows (one Embree ray per vertex towards the sun, once per scene)."""
    texture: bool = True
    """Per-pixel value-noise detail on every surface (≈ 10 % of a frame's time)."""
    far_m: float = 1000.0
    """Depth reported where a ray hits nothing (sky) or hits beyond it."""


RENDER_VERSION = 1
"""Bump when ``SceneRenderer`` output changes (cached synthetic images are then stale)."""


@dataclass
class RayHits:
    """What ``SceneRenderer.cast`` returns, one entry per ray."""

    t: np.ndarray
    """(N,) distance along the (unit) ray, ``inf`` where nothing was hit."""
    prim: np.ndarray
    """(N,) face index, -1 on a miss."""
    u: np.ndarray
    v: np.ndarray
    normal: np.ndarray
    """(N, 3) geometric normal of the face hit (unnormalised, as Embree gives it)."""

    @property
    def hit(self) -> np.ndarray:
        return self.prim >= 0


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals (loose-vertex objects get their face normals)."""
    tri = vertices[faces].astype(np.float64)
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    out = np.zeros((len(vertices), 3))
    for k in range(3):
        for c in range(3):
            out[:, c] += np.bincount(faces[:, k], weights=n[:, c], minlength=len(vertices))
    return out / (np.linalg.norm(out, axis=1, keepdims=True) + 1e-12)


def _rotate(rays: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``rays @ R.T`` without BLAS (on a busy 2-core machine OpenBLAS threads spin: 30 ms
    instead of 0.4 ms for this product, SIM-NOTES)."""
    R = R.astype(np.float32)
    return rays[:, 0:1] * R[:, 0] + rays[:, 1:2] * R[:, 1] + rays[:, 2:3] * R[:, 2]


class SceneRenderer:
    """Embree ray caster for one scene: ``render`` (RGB + depth), ``cast`` (any rays)."""

    def __init__(self, scene: Scene, camera: Camera | None = None, shading: ShadingConfig | None = None):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.scene = scene
        self.camera = camera or make_camera()
        self.shading = shading or ShadingConfig()
        self._embree = rtcore_scene.EmbreeScene()
        self._vertices = np.ascontiguousarray(scene.vertices, np.float32)
        self._faces = np.ascontiguousarray(scene.faces, np.int32)
        TriangleMesh(self._embree, self._vertices, self._faces)
        self._sun = np.asarray(self.shading.sun, float) / np.linalg.norm(self.shading.sun)
        self._face_rgb = self._bake()[self._faces]  # (F, 3 corners, 3)
        self._materials = scene.materials
        self._rays: dict = {}

    # -- rays

    def cast(self, origins: np.ndarray, dirs: np.ndarray, max_dist: float | np.ndarray | None = None) -> RayHits:
        """Nearest hit of each ray (``dirs`` need not be unit; ``t`` is in their length)."""
        o = np.ascontiguousarray(np.broadcast_to(origins, np.shape(dirs)), np.float32)
        d = np.ascontiguousarray(dirs, np.float32)
        if max_dist is None:
            r = self._embree.run(o, d, output=1)
        else:
            dist = np.ascontiguousarray(np.broadcast_to(max_dist, (len(d),)), np.float32)
            r = self._embree.run(o, d, dists=dist, output=1)
        prim = r["primID"]
        t = np.where(prim >= 0, r["tfar"], np.inf)
        return RayHits(t, prim, r["u"], r["v"], r["Ng"])

    def _bake(self) -> np.ndarray:
        """Per-vertex colour × (ambient + sun · n · visible)."""
        n = vertex_normals(self._vertices, self._faces)
        lambert = np.clip(n @ self._sun, 0, 1)
        light = np.ones(len(n))
        if self.shading.shadows:
            lit = lambert > 0
            origins = self._vertices[lit] + 0.05 * n[lit].astype(np.float32)
            hits = self.cast(origins, np.broadcast_to(self._sun.astype(np.float32), origins.shape), 3000.0)
            light[np.flatnonzero(lit)[hits.hit]] = 0.0
        shade = self.shading.ambient + (1 - self.shading.ambient) * lambert * light
        return (self.scene.colors * shade[:, None]).astype(np.float32)

    def camera_rays(self, camera: Camera) -> np.ndarray:
        key = (camera.width, camera.height, camera.hfov_deg)
        if key not in self._rays:
            self._rays[key] = camera.rays_cam().astype(np.float32)
        return self._rays[key]

    # -- images

    def render(self, R_cw: np.ndarray, center: np.ndarray, camera: Camera | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(H, W, 3) uint8 RGB and (H, W) float32 depth (metres along the optical axis)."""
        camera = camera or self.camera
        rays = self.camera_rays(camera)
        dirs = _rotate(rays, np.asarray(R_cw, float))
        hits = self.cast(np.asarray(center, np.float32), dirs)
        image = self.shade(np.asarray(center, np.float32), dirs, hits)
        far = self.shading.far_m
        depth = np.where(hits.hit, np.minimum(hits.t * rays[:, 2], far), far).astype(np.float32)
        return image.reshape(camera.height, camera.width, 3), depth.reshape(camera.height, camera.width)

    def shade(self, origin: np.ndarray, dirs: np.ndarray, hits: RayHits) -> np.ndarray:
        """Colours of rays from one origin: sky where they miss, the baked surface where
        they hit (with texture, windows, water reflection and haze). uint8 (N, 3)."""
        horizon, zenith = (np.asarray(c, np.float32) for c in self.scene.sky)
        image = np.empty((len(dirs), 3), np.float32)
        sky = ~hits.hit
        if sky.any():
            d = dirs[sky]
            up = np.clip(d[:, 2], 0, 1)[:, None]
            lift = np.abs(d[:, 2]) + 0.3
            clouds = fbm(d[:, 0] / lift * 3, d[:, 1] / lift * 3, 3, 1.0, 99)
            image[sky] = horizon * (1 - up) + zenith * up + 0.15 * (clouds[:, None] - 0.5)
        idx = np.flatnonzero(hits.hit)
        if len(idx):
            prim, t = hits.prim[idx], hits.t[idx]
            u, v = hits.u[idx, None], hits.v[idx, None]
            corners = self._face_rgb[prim]
            col = corners[:, 0] * (1 - u - v) + corners[:, 1] * u + corners[:, 2] * v
            p = origin + dirs[idx] * t[:, None]
            mat = self._materials[prim]
            if self.shading.texture:
                detail = value_noise(p[:, 0] * 1.3 + p[:, 2] * 0.7, p[:, 1] * 1.3 - p[:, 2] * 0.5, 7)
                col = col * (0.84 + 0.32 * detail)[:, None]
            b = np.flatnonzero(mat == BUILDING)
            if len(b):
                col[b] = self._windows(p[b], hits.normal[idx[b]], col[b])
            w = np.flatnonzero(mat == WATER)
            if len(w):
                cos = np.abs(dirs[idx[w], 2])
                fresnel = (0.02 + 0.98 * (1 - cos) ** 5)[:, None]
                col[w] = col[w] * (1 - fresnel) + horizon * fresnel
            haze = (1 - np.exp(-t / self.scene.haze_m))[:, None]
            image[idx] = col * (1 - haze) + horizon * haze
        return np.clip(image * 255 + 0.5, 0, 255).astype(np.uint8)

    @staticmethod
    def _windows(p: np.ndarray, normal: np.ndarray, col: np.ndarray) -> np.ndarray:
        """A grid of windows (3.2-m floors, 2.6-m bays) on vertical building faces."""
        n = np.abs(normal)
        along = np.where(n[:, 0] > n[:, 1], p[:, 1], p[:, 0])
        fz, fu = p[:, 2] / 3.2, along / 2.6
        fz_frac, fu_frac = fz - np.floor(fz), fu - np.floor(fu)
        window = (fz_frac > 0.3) & (fz_frac < 0.85) & (fu_frac > 0.2) & (fu_frac < 0.8) & (n[:, 2] < 0.5 * np.linalg.norm(normal, axis=1))
        lit = value_noise(np.floor(fu), np.floor(fz), 3) > 0.9
        glass = np.where(lit[:, None], [0.85, 0.78, 0.55], [0.18, 0.24, 0.32]).astype(np.float32)
        return np.where(window[:, None], glass * (0.6 + 0.4 * col.mean(1, keepdims=True)), col)

    def top_down(self, center_xy, half_m: float, pixels: int = 256) -> tuple[np.ndarray, tuple]:
        """An orthographic map looking straight down (for trajectory plots):
        (pixels, pixels, 3) uint8 and matplotlib's extent (x0, x1, y0, y1)."""
        cx, cy = center_xy
        g = (np.arange(pixels) + 0.5) / pixels * 2 * half_m - half_m
        xx, yy = np.meshgrid(cx + g, cy - g)  # image rows go from +y (top) down
        top = float(self.scene.vertices[:, 2].max()) + 10
        origins = np.stack([xx.ravel(), yy.ravel(), np.full(xx.size, top)], 1).astype(np.float32)
        dirs = np.broadcast_to(np.array([0, 0, -1], np.float32), origins.shape)
        hits = self.cast(origins, dirs)
        image = np.full((xx.size, 3), 255, np.uint8)
        if hits.hit.any():
            corners = self._face_rgb[hits.prim[hits.hit]]
            u, v = hits.u[hits.hit, None], hits.v[hits.hit, None]
            col = corners[:, 0] * (1 - u - v) + corners[:, 1] * u + corners[:, 2] * v
            image[hits.hit] = np.clip(col * 255, 0, 255).astype(np.uint8)
        return image.reshape(pixels, pixels, 3), (cx - half_m, cx + half_m, cy - half_m, cy + half_m)


class CombinedRenderer(SceneRenderer):
    """A scene's renderer plus a few more triangles (an obstacle placed for one start) in a
    second Embree scene: each ray takes the nearer of the two hits. The scene's Embree
    BVH and baked lighting are reused (building them again costs ≈ 0.7 s per start); the
    added triangles are lit the same way, with shadows cast by the scene onto them.
    ``scene`` is the whole scene (base mesh + the added triangles, in that order)."""

    def __init__(self, base: SceneRenderer, scene: Scene):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        self.base, self.scene, self.camera, self.shading = base, scene, base.camera, base.shading
        self._offset = len(base._faces)
        self._vertices = np.ascontiguousarray(scene.vertices[len(base._vertices):], np.float32)
        self._faces = np.ascontiguousarray(scene.faces[self._offset:] - len(base._vertices), np.int32)
        self._embree = rtcore_scene.EmbreeScene()
        TriangleMesh(self._embree, self._vertices, self._faces)
        self._sun = base._sun
        extra = scene.colors[len(base._vertices):]
        self._face_rgb = np.concatenate([base._face_rgb, self._bake_added(extra)[self._faces]])
        self._materials = scene.materials
        self._rays = base._rays

    def _bake_added(self, colors: np.ndarray) -> np.ndarray:
        n = vertex_normals(self._vertices, self._faces)
        lambert = np.clip(n @ self._sun, 0, 1)
        light = np.ones(len(n))
        if self.shading.shadows:
            origins = self._vertices + 0.05 * n.astype(np.float32)
            hits = self.base.cast(origins, np.broadcast_to(self._sun.astype(np.float32), origins.shape), 3000.0)
            light[hits.hit] = 0.0
        shade = self.shading.ambient + (1 - self.shading.ambient) * lambert * light
        return (colors * shade[:, None]).astype(np.float32)

    def cast(self, origins: np.ndarray, dirs: np.ndarray, max_dist=None) -> RayHits:
        a = self.base.cast(origins, dirs, max_dist)
        o = np.ascontiguousarray(np.broadcast_to(origins, np.shape(dirs)), np.float32)
        d = np.ascontiguousarray(dirs, np.float32)
        if max_dist is None:
            r = self._embree.run(o, d, output=1)
        else:
            r = self._embree.run(o, d, dists=np.ascontiguousarray(np.broadcast_to(max_dist, (len(d),)), np.float32),
                                 output=1)
        t = np.where(r["primID"] >= 0, r["tfar"], np.inf)
        near = t < a.t
        if not near.any():
            return a
        return RayHits(np.where(near, t, a.t), np.where(near, r["primID"] + self._offset, a.prim),
                       np.where(near, r["u"], a.u), np.where(near, r["v"], a.v),
                       np.where(near[:, None], r["Ng"], a.normal))
