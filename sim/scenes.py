"""Procedural scenes for the flight simulator: ten natural types and a city, from (type, seed).

Why procedural: the paper flies over InfiniGen scenes (≈ 20 min each to generate) and
Google-Earth city scans; a user of ours must evaluate on a laptop CPU in minutes. A scene
here takes 0.1–0.5 s and is a pure function of ``(kind, seed, config)``: the same inputs
give the same vertices, faces and colours on every machine.

One triangle mesh serves both the renderer (Embree rays, ``sim.render``) and the
collision check (python-fcl, ``sim.collision``), so what the drone sees is exactly what it
can hit. Obstacles exist in the flight band (trees 6–28 m, rocks, icebergs, cliffs,
buildings up to 120 m, a 150–220 m tower, poles and wires at 9–10 m), or collision would
mean nothing.

Mesh layout: terrain is one indexed grid (shared vertices: smooth shading); every object
(box, cone, crown, rock) has its own, unshared vertices, so per-vertex colours and normals
stay flat per face (shared vertices would blur box edges). ``materials`` tells the
renderer what a face is (water reflects the sky, buildings get windows).

Seeds: training scenes use seeds in ``[0, 10⁶)``, evaluation scenes ``[10⁶, 2·10⁶)``
(``scene_ids``), so a policy is never evaluated on a scene it could have trained on.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sim.world import fbm, value_noise

NATURAL_TYPES = ("arctic", "canyon", "cliff", "coast", "desert", "forest", "mountain",
                 "plain", "river", "snowy_mountain")
"""The paper's ten InfiniGen scene types (supplementary: "Experiment Details")."""
SCENE_TYPES = NATURAL_TYPES + ("city",)
"""Every scene kind ``make_scene`` builds."""
SCENE_TYPE_IDS = {"arctic": 0, "canyon": 1, "cliff": 2, "coast": 3, "desert": 4, "forest": 5, "mountain": 6,
                  "plain": 7, "river": 8, "snowy_mountain": 9, "city": 10}
"""A fixed number per scene type, mixed into its scene seeds and start seeds. Written out
once (the values are the types' positions in ``SCENE_TYPES`` when this table was made, so
every scene and start made before it stays the same) and never recomputed: a new type
gets the next unused number here, wherever it goes in ``SCENE_TYPES``, and every
existing type keeps its scenes and starts (before, the seed was the type's position in
``SCENE_TYPES``: a type added in alphabetical order renumbered every later one)."""


def scene_type_id(kind: str) -> int:
    """The fixed id of a scene type (``SCENE_TYPE_IDS``); an unknown type is an error naming it."""
    try:
        return SCENE_TYPE_IDS[kind]
    except KeyError:
        raise ValueError(f"scene type {kind!r} has no id in sim.scenes.SCENE_TYPE_IDS (give a new type the "
                         f"next unused number there: {max(SCENE_TYPE_IDS.values()) + 1})") from None


TRAIN_SEED_BASE = 0
EVAL_SEED_BASE = 1_000_000
SPLIT_SIZE = 1_000_000
"""Training scene seeds are ``[0, 10⁶)``, evaluation seeds ``[10⁶, 2·10⁶)``: disjoint."""

# Face materials (``Scene.materials``): what the renderer shades specially.
GROUND, WATER, TREE, ROCK, BUILDING, ROAD, METAL = range(7)
MATERIAL_NAMES = ("ground", "water", "tree", "rock", "building", "road", "metal")


@dataclass(frozen=True)
class SceneId:
    """Names one scene: its kind and seed (``"forest-1000003"``)."""

    kind: str
    seed: int

    def __str__(self) -> str:
        return f"{self.kind}-{self.seed}"

    @classmethod
    def parse(cls, text: str) -> "SceneId":
        kind, _, seed = str(text).rpartition("-")
        return cls(kind, int(seed))

    @property
    def split(self) -> str:
        return split_of(self.seed)


def split_of(seed: int) -> str:
    """``"train"`` or ``"eval"``: which side of the disjoint seed ranges a scene seed is on."""
    if TRAIN_SEED_BASE <= seed < TRAIN_SEED_BASE + SPLIT_SIZE:
        return "train"
    if EVAL_SEED_BASE <= seed < EVAL_SEED_BASE + SPLIT_SIZE:
        return "eval"
    raise ValueError(f"scene seed {seed} is in neither the training nor the evaluation range")


def scene_ids(split: str, count: int, kinds=SCENE_TYPES, offset: int = 0) -> list[SceneId]:
    """``count`` scenes of a split, kinds in turn (scene i: ``kinds[i % len(kinds)]``,
    seed ``base + offset + i``). The same call always names the same scenes."""
    base = {"train": TRAIN_SEED_BASE, "eval": EVAL_SEED_BASE}[split]
    if offset < 0 or offset + count > SPLIT_SIZE:
        raise ValueError("scene index out of the split's range")
    return [SceneId(kinds[i % len(kinds)], base + (offset + i) % SPLIT_SIZE) for i in range(count)]


@dataclass
class SceneConfig:
    """How big and how detailed a generated scene is (the defaults are the evaluation size)."""

    size_m: float = 480.0
    """Side of the square scene, metres (centred on the origin). A 10-s flight at 7.5 m/s
    covers 75 m; spawns are drawn in the central part."""
    cell_m: float = 2.0
    """Terrain grid spacing, metres (480 m / 2 m: 115k terrain triangles)."""
    density: float = 1.0
    """Multiplier on trees, rocks, poles per hectare (tests use tiny scenes, not fewer trees)."""
    skirt: bool = True
    """Ground (and water) around the square out to ``SKIRT_M``: no frame shows past the
    scene's edge. False: the square ends at its edge, as before issue 19 (the SfM stress
    clips keep that: their thresholds were calibrated on those renders)."""


@dataclass
class Scene:
    """A triangle mesh with colours: what ``make_scene`` returns and every part of ``sim`` reads."""

    kind: str
    seed: int
    vertices: np.ndarray
    """(V, 3) float32, metres; z is up."""
    faces: np.ndarray
    """(F, 3) int32 vertex indices, counter-clockwise seen from outside (normals point out)."""
    colors: np.ndarray
    """(V, 3) float32 albedo in 0..1 (lighting is baked by the renderer)."""
    materials: np.ndarray
    """(F,) uint8: GROUND, WATER, TREE, ROCK, BUILDING, ROAD, METAL."""
    size_m: float
    water_level: float | None = None
    """Height of the water surface, metres, or None (the water is part of the mesh: it collides)."""
    sky: tuple[tuple[float, float, float], tuple[float, float, float]] = ((0.8, 0.88, 0.98), (0.35, 0.55, 0.9))
    """Sky colour at the horizon and the zenith."""
    haze_m: float = 1200.0
    """Distance at which haze covers 63 % of a surface's colour."""
    counts: dict = field(default_factory=dict)
    """How many objects of each sort were placed (trees, rocks, buildings, poles, wires)."""

    @property
    def id(self) -> SceneId:
        return SceneId(self.kind, self.seed)

    @property
    def triangles(self) -> int:
        return len(self.faces)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.vertices.min(0), self.vertices.max(0)


# ---------------------------------------------------------------- mesh building blocks

def _fix_winding(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Faces of a convex template turned so their normals point away from its centre."""
    centre = V.mean(0)
    tri = V[F]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = (n * (tri.mean(1) - centre)).sum(1) < 0
    F = F.copy()
    F[flip] = F[flip][:, ::-1]
    return F


def _box_template() -> tuple[np.ndarray, np.ndarray]:
    """Unit box: x, y in [-0.5, 0.5], z in [0, 1] (bottom on the ground)."""
    V = np.array([[x, y, z] for z in (0, 1) for y in (-0.5, 0.5) for x in (-0.5, 0.5)], float)
    F = np.array([[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
                  [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]])
    return V, _fix_winding(V, F)


def _cone_template(sides: int = 7) -> tuple[np.ndarray, np.ndarray]:
    """Cone: base radius 1 at z = 0, apex at z = 1, closed at the base."""
    a = 2 * np.pi * np.arange(sides) / sides
    V = np.r_[np.c_[np.cos(a), np.sin(a), np.zeros(sides)], [[0, 0, 1], [0, 0, 0]]]
    apex, base = sides, sides + 1
    F = [[i, (i + 1) % sides, apex] for i in range(sides)] + [[(i + 1) % sides, i, base] for i in range(sides)]
    return V, _fix_winding(V, np.array(F))


def _icosahedron() -> tuple[np.ndarray, np.ndarray]:
    t = (1 + 5 ** 0.5) / 2
    V = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], float)
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    F = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                  [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]])
    return V, _fix_winding(V, F)


BOX = _box_template()
CONE = _cone_template()
ICO = _icosahedron()


def _yaw_scale(yaw: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """(N, 3, 3) linear maps: scale along x, y, z, then turn about z by yaw."""
    c, s = np.cos(yaw), np.sin(yaw)
    A = np.zeros((len(yaw), 3, 3))
    A[:, 0, 0], A[:, 0, 1] = c * scale[:, 0], -s * scale[:, 1]
    A[:, 1, 0], A[:, 1, 1] = s * scale[:, 0], c * scale[:, 1]
    A[:, 2, 2] = scale[:, 2]
    return A


def _instances(template, A: np.ndarray, t: np.ndarray, template_vertices=None) -> np.ndarray:
    """(N·m, 3, 3) triangles of N affine copies ``A_n x + t_n`` of a template (m faces).
    ``template_vertices`` (N, k, 3) gives each copy its own template vertices (rocks).
    Each A has a positive determinant, so the outward winding survives."""
    V, F = template
    if template_vertices is None:
        tris = V[F][None]  # (1, m, 3, 3)
    else:
        tris = template_vertices[:, F]  # (N, m, 3, 3)
    out = np.einsum("nij,nmkj->nmki", A, np.broadcast_to(tris, (len(A),) + tris.shape[1:]))
    return (out + t[:, None, None, :]).reshape(-1, 3, 3)


class _MeshBuilder:
    """Collects parts (an indexed grid, batches of loose triangles) into one mesh."""

    def __init__(self):
        self.V, self.F, self.C, self.M = [], [], [], []
        self.n = 0

    def add_indexed(self, V, F, colors, material) -> None:
        self.V.append(np.asarray(V, np.float32))
        self.F.append(np.asarray(F, np.int64) + self.n)
        self.C.append(np.asarray(colors, np.float32))
        self.M.append(np.full(len(F), material, np.uint8))
        self.n += len(V)

    def add_triangles(self, tris: np.ndarray, colors: np.ndarray, material) -> None:
        """Loose triangles (T, 3, 3); colours per triangle (T, 3) or per corner (T, 3, 3)."""
        if not len(tris):
            return
        colors = np.asarray(colors, np.float32)
        if colors.ndim == 2:
            colors = np.repeat(colors[:, None], 3, 1)
        self.add_indexed(tris.reshape(-1, 3), np.arange(3 * len(tris)).reshape(-1, 3),
                         colors.reshape(-1, 3), material)

    def build(self):
        return (np.concatenate(self.V), np.concatenate(self.F).astype(np.int32),
                np.clip(np.concatenate(self.C), 0, 1), np.concatenate(self.M))


def _noise(X, Y, wavelength_m: float, octaves: int, seed: int) -> np.ndarray:
    """fBm value noise in about [0, 1] at a feature size of ``wavelength_m``."""
    return fbm(np.asarray(X) / wavelength_m, np.asarray(Y) / wavelength_m, octaves, 1.0, seed)


def _ridged(X, Y, wavelength_m: float, octaves: int, seed: int) -> np.ndarray:
    """Ridged multifractal: sharp crests where the noise crosses its middle (mountain ridges)."""
    total, amp, norm, freq = 0.0, 1.0, 0.0, 1.0 / wavelength_m
    for octave in range(octaves):
        n = 1 - np.abs(2 * value_noise(X * freq, Y * freq, seed + 31 * octave) - 1)
        total = total + amp * n * n
        norm += amp
        amp *= 0.5
        freq *= 2.03
    return total / norm


def _unit(a: np.ndarray) -> np.ndarray:
    return (a - a.min()) / max(float(np.ptp(a)), 1e-9)


def _smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0, 1)
    return t * t * (3 - 2 * t)


def _lerp(a, b, t):
    t = np.asarray(t)[..., None]
    return np.asarray(a) * (1 - t) + np.asarray(b) * t


SKIRT_M = 20_000.0
"""Half-side of the horizon skirt: ground (and water) around the square scene out to 20 km,
so no rendered frame shows sky below the horizon past the scene's edge (haze turns it into
the horizon colour long before its end: 99 % at 6 km). Nothing flies there: flights and
starts stay inside the scene."""


def _skirt(grid, colors: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(V, F, colours) of a ring of ground from the grid's border out to ``SKIRT_M``: each
    border vertex is pushed outwards (radially, in the square's metric) at its own height,
    so the terrain's edge continues as a plateau to the horizon. Faces point up."""
    n = grid.n
    ring = ([(0, i) for i in range(n)] + [(i, n) for i in range(n)] + [(n, n - i) for i in range(n)]
            + [(n - i, 0) for i in range(n)])  # (iy, ix) round the border, no repeats
    iy, ix = np.array(ring).T
    inner = np.stack([grid.X[iy, ix], grid.Y[iy, ix], grid.H[iy, ix]], 1)
    k = SKIRT_M / (grid.size / 2)
    outer = np.c_[inner[:, :2] * k, inner[:, 2]]
    m = len(ring)
    V = np.concatenate([inner, outer])
    a, b = np.arange(m), (np.arange(m) + 1) % m
    F = np.concatenate([np.stack([a, b, b + m], 1), np.stack([a, b + m, a + m], 1)])
    tri = V[F]
    up = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])[:, 2]
    F[up < 0] = F[up < 0][:, ::-1]
    C = colors.reshape(grid.n + 1, grid.n + 1, 3)[iy, ix]
    return V, F, np.concatenate([C, C * 0.95])


class _Grid:
    """The terrain height field on a regular grid, with bilinear lookup for placing objects."""

    def __init__(self, size_m: float, cell_m: float):
        n = max(2, int(round(size_m / cell_m)))
        self.size, self.n = size_m, n
        self.g = np.linspace(-size_m / 2, size_m / 2, n + 1)
        self.X, self.Y = np.meshgrid(self.g, self.g, indexing="xy")  # [iy, ix]
        self.H = np.zeros_like(self.X)

    def height(self, x, y) -> np.ndarray:
        step = self.size / self.n
        fx = np.clip((np.asarray(x) + self.size / 2) / step, 0, self.n - 1e-6)
        fy = np.clip((np.asarray(y) + self.size / 2) / step, 0, self.n - 1e-6)
        ix, iy = fx.astype(int), fy.astype(int)
        tx, ty = fx - ix, fy - iy
        H = self.H
        return ((H[iy, ix] * (1 - tx) + H[iy, ix + 1] * tx) * (1 - ty)
                + (H[iy + 1, ix] * (1 - tx) + H[iy + 1, ix + 1] * tx) * ty)

    def normals(self) -> np.ndarray:
        step = self.size / self.n
        gy, gx = np.gradient(self.H, step)
        n = np.stack([-gx, -gy, np.ones_like(gx)], -1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        V = np.stack([self.X, self.Y, self.H], -1).reshape(-1, 3)
        idx = np.arange((self.n + 1) ** 2).reshape(self.n + 1, self.n + 1)
        a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
        F = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
        return V, F


# ---------------------------------------------------------------- natural scenes

@dataclass(frozen=True)
class Style:
    """How one natural scene type looks and what stands in it."""

    low: tuple
    """Ground colour at the lowest elevations."""
    high: tuple
    """Ground colour at the highest elevations."""
    rock: tuple
    """Colour of steep slopes."""
    sky: tuple = ((0.80, 0.88, 0.98), (0.35, 0.55, 0.90))
    snow_line: float | None = None
    """Elevation fraction (0..1 of the relief) above which flat ground is snow."""
    sand: tuple | None = None
    """Beach colour just above the water line."""
    water: tuple = (0.10, 0.25, 0.35)
    trees_per_ha: float = 0.0
    tree_kind: str = "mixed"
    """"conifer", "broadleaf" or "mixed"."""
    tree_height: tuple = (8.0, 22.0)
    tree_line: float = 1.0
    """Elevation fraction above which no tree grows."""
    crown: tuple = (0.16, 0.32, 0.12)
    rocks_per_ha: float = 0.0
    rock_size: tuple = (1.0, 4.0)
    rock_color: tuple = (0.45, 0.43, 0.40)
    haze_m: float = 1200.0
    steep_slope: float = 0.35
    """1 − n_z above which the ground shows rock."""


STYLES = {
    "arctic": Style(low=(0.78, 0.84, 0.90), high=(0.93, 0.95, 0.98), rock=(0.55, 0.62, 0.70),
                    sky=((0.86, 0.90, 0.95), (0.45, 0.60, 0.85)), water=(0.05, 0.16, 0.26),
                    rocks_per_ha=4.0, rock_size=(3.0, 14.0), rock_color=(0.88, 0.93, 0.98), haze_m=900.0),
    "canyon": Style(low=(0.62, 0.34, 0.20), high=(0.80, 0.52, 0.32), rock=(0.58, 0.30, 0.18),
                    sky=((0.95, 0.88, 0.78), (0.40, 0.58, 0.88)), water=(0.18, 0.30, 0.28),
                    trees_per_ha=1.5, tree_kind="broadleaf", tree_height=(3.0, 7.0), crown=(0.30, 0.35, 0.15),
                    rocks_per_ha=5.0, rock_size=(1.5, 7.0), rock_color=(0.55, 0.32, 0.20), steep_slope=0.25),
    "cliff": Style(low=(0.30, 0.45, 0.20), high=(0.40, 0.52, 0.25), rock=(0.50, 0.48, 0.45),
                   sand=(0.80, 0.74, 0.58), water=(0.06, 0.22, 0.32),
                   trees_per_ha=8.0, tree_kind="mixed", tree_height=(6.0, 18.0),
                   rocks_per_ha=3.0, rock_size=(1.5, 6.0), steep_slope=0.3),
    "coast": Style(low=(0.35, 0.50, 0.22), high=(0.28, 0.42, 0.18), rock=(0.50, 0.48, 0.45),
                   sand=(0.85, 0.79, 0.60), water=(0.05, 0.25, 0.35), sky=((0.88, 0.94, 1.0), (0.30, 0.58, 0.95)),
                   trees_per_ha=6.0, tree_kind="broadleaf", tree_height=(6.0, 16.0),
                   rocks_per_ha=3.0, rock_size=(1.0, 4.5)),
    "desert": Style(low=(0.85, 0.68, 0.44), high=(0.78, 0.55, 0.32), rock=(0.62, 0.42, 0.27),
                    sky=((0.98, 0.91, 0.78), (0.50, 0.68, 0.95)), rocks_per_ha=1.5,
                    rock_size=(3.0, 14.0), rock_color=(0.62, 0.44, 0.30), haze_m=1500.0, steep_slope=0.45),
    "forest": Style(low=(0.22, 0.36, 0.14), high=(0.30, 0.42, 0.18), rock=(0.40, 0.38, 0.33),
                    trees_per_ha=80.0, tree_kind="mixed", tree_height=(10.0, 28.0), crown=(0.12, 0.28, 0.10),
                    rocks_per_ha=2.0, rock_size=(0.8, 3.0), haze_m=900.0),
    "mountain": Style(low=(0.28, 0.42, 0.18), high=(0.55, 0.55, 0.50), rock=(0.45, 0.43, 0.42),
                      snow_line=0.85, trees_per_ha=14.0, tree_kind="conifer", tree_height=(8.0, 24.0),
                      tree_line=0.45, crown=(0.10, 0.24, 0.10), rocks_per_ha=3.0, rock_size=(1.5, 6.0),
                      haze_m=1800.0),
    "plain": Style(low=(0.38, 0.55, 0.22), high=(0.55, 0.60, 0.28), rock=(0.45, 0.43, 0.38),
                   trees_per_ha=4.0, tree_kind="broadleaf", tree_height=(7.0, 18.0), crown=(0.18, 0.34, 0.12),
                   rocks_per_ha=1.0, rock_size=(0.8, 2.5), haze_m=1400.0),
    "river": Style(low=(0.30, 0.46, 0.20), high=(0.42, 0.50, 0.24), rock=(0.45, 0.42, 0.38),
                   sand=(0.62, 0.58, 0.45), water=(0.10, 0.24, 0.28),
                   trees_per_ha=16.0, tree_kind="mixed", tree_height=(8.0, 24.0),
                   rocks_per_ha=2.0, rock_size=(0.8, 3.5)),
    "snowy_mountain": Style(low=(0.40, 0.42, 0.36), high=(0.94, 0.95, 0.98), rock=(0.35, 0.35, 0.38),
                            sky=((0.85, 0.90, 0.96), (0.28, 0.45, 0.80)), snow_line=0.3,
                            trees_per_ha=3.0, tree_kind="conifer", tree_height=(8.0, 20.0), tree_line=0.25,
                            crown=(0.10, 0.20, 0.12), rocks_per_ha=3.0, rock_size=(2.0, 8.0),
                            rock_color=(0.38, 0.38, 0.40), haze_m=2000.0, steep_slope=0.45),
}


def _heights(kind: str, grid: _Grid, rng: np.random.Generator) -> tuple[np.ndarray, float | None]:
    """The height field of a natural type (metres) and its water level (or None)."""
    X, Y, S = grid.X, grid.Y, grid.size
    s = [int(v) for v in rng.integers(0, 2**20, 8)]
    theta = float(rng.uniform(0, 2 * np.pi))
    along = X * np.cos(theta) + Y * np.sin(theta)
    if kind == "plain":
        h = 8 * _unit(_noise(X, Y, 220, 4, s[0])) + 1.5 * _noise(X, Y, 25, 2, s[1])
        return h, (1.2 if rng.random() < 0.5 else None)
    if kind == "forest":
        return 32 * _unit(_noise(X, Y, 240, 5, s[0])), None
    if kind == "mountain":
        return 150 * _unit(_noise(X, Y, 380, 6, s[0])) ** 1.4, None
    if kind == "snowy_mountain":
        return 190 * _unit(_ridged(X, Y, 320, 5, s[0])) ** 1.6 + 4 * _noise(X, Y, 30, 3, s[1]), None
    if kind == "desert":
        warp = 60 * _noise(X, Y, 180, 3, s[0])
        wavelength = float(rng.uniform(55, 90))
        dunes = np.abs(np.sin(np.pi * (along + warp) / wavelength)) ** 1.6
        return 11 * dunes * (0.4 + _unit(_noise(X, Y, 260, 3, s[1]))) + 18 * _unit(_noise(X, Y, 420, 3, s[2])), None
    if kind == "canyon":
        channel = _smoothstep(0.62, 0.9, _unit(_ridged(X, Y, 260, 3, s[0])))
        h = 72 + 10 * _noise(X, Y, 200, 3, s[1]) - 66 * channel
        step = 9.0
        frac = h / step - np.floor(h / step)
        terraced = (np.floor(h / step) + _smoothstep(0.75, 1.0, frac)) * step
        h = 0.25 * h + 0.75 * terraced + 1.2 * _noise(X, Y, 15, 2, s[2])
        return h, float(h.min() + 2.5)
    if kind == "cliff":
        edge = along + 80 * (_noise(X, Y, 170, 3, s[0]) - 0.5)
        top = _smoothstep(-7, 7, edge)
        h = 55 * top + 6 * _noise(X, Y, 60, 4, s[1]) + top * 12 * _noise(X, Y, 220, 3, s[2]) - 2
        return h, 1.0
    if kind == "coast":
        h = 30 * _unit(_noise(X, Y, 260, 5, s[0])) - 14 + 55 * along / S
        return h, 0.0
    if kind == "river":
        across = -X * np.sin(theta) + Y * np.cos(theta)
        centre = 55 * np.sin(2 * np.pi * along / float(rng.uniform(220, 360)) + float(rng.uniform(0, 6.3)))
        centre = centre + 60 * (_noise(X, Y, 300, 2, s[0]) - 0.5)
        dist = np.abs(across - centre)
        h = 32 * _smoothstep(12, 170, dist) + 7 * _unit(_noise(X, Y, 120, 4, s[1])) - 5 * (1 - _smoothstep(0, 16, dist))
        return h, 1.0
    if kind == "arctic":
        h = 12 * _unit(_noise(X, Y, 200, 5, s[0])) - 6.5 + 3 * _ridged(X, Y, 60, 2, s[1])
        return h, 0.0
    raise ValueError(f"unknown natural scene type {kind!r}")


def _scatter(rng, grid: _Grid, per_ha: float, density: float, mask_fn) -> tuple[np.ndarray, np.ndarray]:
    """Random points (x, y) at about ``per_ha`` per hectare where ``mask_fn(x, y)`` (0..1) allows."""
    area_ha = grid.size ** 2 / 1e4
    n = int(rng.poisson(per_ha * density * area_ha * 2)) if per_ha > 0 else 0
    half = grid.size / 2 - 2
    x, y = rng.uniform(-half, half, n), rng.uniform(-half, half, n)
    keep = rng.random(n) < mask_fn(x, y) * 0.5
    return x[keep], y[keep]


def _jitter(rng, base, n, amount=0.08):
    return np.clip(np.asarray(base) * (1 + amount * rng.normal(size=(n, 1))) + 0.03 * rng.normal(size=(n, 3)), 0, 1)


def _add_trees(mb: _MeshBuilder, rng, x, y, z, heights, kind: str, crown, trunk=(0.30, 0.20, 0.12)):
    """Trees as real geometry: a trunk box and a crown (one or two cones, or an icosahedron)."""
    n = len(x)
    if not n:
        return
    yaw = rng.uniform(0, 2 * np.pi, n)
    conifer = np.full(n, kind == "conifer") if kind != "mixed" else rng.random(n) < 0.5
    trunk_w = 0.25 + 0.02 * heights
    trunk_h = np.where(conifer, 0.3, 0.45) * heights
    A = _yaw_scale(yaw, np.c_[trunk_w, trunk_w, trunk_h + 0.6])
    tris = _instances(BOX, A, np.c_[x, y, z - 0.6])
    mb.add_triangles(tris, np.repeat(_jitter(rng, trunk, n), 12, 0), TREE)
    colors = _jitter(rng, crown, n, 0.15)
    c = conifer
    if c.any():  # two stacked cones
        r = 0.22 * heights[c]
        for lo, hi, w in ((0.25, 0.75, 1.0), (0.55, 1.0, 0.7)):
            A = _yaw_scale(yaw[c], np.c_[r * w, r * w, (hi - lo) * heights[c]])
            tris = _instances(CONE, A, np.c_[x[c], y[c], z[c] + lo * heights[c]])
            mb.add_triangles(tris, np.repeat(colors[c] * (0.9 + 0.2 * w), len(CONE[1]), 0), TREE)
    b = ~conifer
    if b.any():  # a round crown
        r = 0.3 * heights[b]
        A = _yaw_scale(yaw[b], np.c_[r, r, 0.85 * r])
        tris = _instances(ICO, A, np.c_[x[b], y[b], z[b] + heights[b] - 0.85 * r])
        mb.add_triangles(tris, np.repeat(colors[b], len(ICO[1]), 0), TREE)


def _add_rocks(mb: _MeshBuilder, rng, x, y, z, sizes, color, material=ROCK):
    """Rocks (or icebergs): icosahedra with each vertex pushed in or out, half buried."""
    n = len(x)
    if not n:
        return
    V = ICO[0][None] * rng.uniform(0.7, 1.25, (n, len(ICO[0]), 1))
    A = _yaw_scale(rng.uniform(0, 2 * np.pi, n), np.c_[sizes, sizes * rng.uniform(0.6, 1.0, n), sizes * rng.uniform(0.4, 0.8, n)])
    tris = _instances(ICO, A, np.c_[x, y, z], template_vertices=V)
    shade = np.repeat(_jitter(rng, color, n, 0.12), len(ICO[1]), 0) * rng.uniform(0.85, 1.1, (n * len(ICO[1]), 1))
    mb.add_triangles(tris, shade, material)


def _natural(kind: str, seed: int, config: SceneConfig) -> Scene:
    style = STYLES[kind]
    rng = np.random.default_rng([scene_type_id(kind), seed])
    grid = _Grid(config.size_m, config.cell_m)
    grid.H, water = _heights(kind, grid, rng)
    H, X, Y = grid.H, grid.X, grid.Y
    lo, hi = float(H.min()), float(H.max())
    elev = (H - lo) / max(hi - lo, 1e-9)
    normals = grid.normals()
    slope = 1 - normals[..., 2]
    s = [int(v) for v in rng.integers(0, 2**20, 4)]
    patch = _noise(X, Y, 40, 3, s[0])
    color = _lerp(style.low, style.high, np.clip(elev + 0.35 * (patch - 0.5), 0, 1))
    color = color * (0.85 + 0.3 * _noise(X, Y, 9, 2, s[1]))[..., None]
    if kind == "canyon":  # sandstone bands
        color = color * (0.88 + 0.12 * np.sin(H / 2.7))[..., None]
    steep = _smoothstep(style.steep_slope, style.steep_slope + 0.15, slope)
    color = _lerp(color, style.rock, steep)
    if style.snow_line is not None:
        snow = _smoothstep(style.snow_line - 0.05, style.snow_line + 0.05, elev + 0.1 * (patch - 0.5)) * (1 - steep)
        color = _lerp(color, (0.95, 0.96, 0.99), snow)
    if water is not None and style.sand is not None:
        color = _lerp(color, style.sand, (1 - _smoothstep(water + 0.5, water + 2.5, H)) * (1 - steep))
    mb = _MeshBuilder()
    V, F = grid.mesh()
    mb.add_indexed(V, F, color.reshape(-1, 3), GROUND)
    if config.skirt:
        mb.add_indexed(*_skirt(grid, color.reshape(-1, 3)), GROUND)
    if water is not None:  # one flat sheet over the whole scene and its skirt: it collides like the ground
        half = SKIRT_M if config.skirt else grid.size / 2
        quad = np.array([[-half, -half, water], [half, -half, water], [half, half, water], [-half, half, water]])
        wcol = np.array(style.water)
        mb.add_indexed(quad, [[0, 1, 2], [0, 2, 3]], np.tile(wcol, (4, 1)), WATER)
    counts = {}

    def fraction(x, y):
        return (grid.height(x, y) - lo) / max(hi - lo, 1e-9)

    def slope_at(x, y):
        step = grid.size / grid.n
        gx = (grid.height(x + step, y) - grid.height(x - step, y)) / (2 * step)
        gy = (grid.height(x, y + step) - grid.height(x, y - step)) / (2 * step)
        return 1 - 1 / np.sqrt(1 + gx * gx + gy * gy)

    dry = (lambda x, y: grid.height(x, y) > water + 0.8) if water is not None else (lambda x, y: np.ones(len(x), bool))

    def tree_mask(x, y):
        # forests, plains and coasts grow trees in patches; elsewhere wherever the ground allows
        base = _smoothstep(0.35, 0.6, _noise(x, y, 90, 3, s[2])) if kind in ("forest", "plain", "coast") else 1.0
        ok = dry(x, y) & (slope_at(x, y) < 0.25) & (fraction(x, y) <= style.tree_line)
        return np.where(ok, base, 0.0)

    tx, ty = _scatter(rng, grid, style.trees_per_ha, config.density, tree_mask)
    th = rng.uniform(*style.tree_height, len(tx))
    _add_trees(mb, rng, tx, ty, grid.height(tx, ty), th, style.tree_kind, style.crown)
    counts["trees"] = len(tx)

    # rocks on gentle ground; in the arctic: icebergs in the water and seracs on the ice
    rx, ry = _scatter(rng, grid, style.rocks_per_ha, config.density,
                      lambda x, y: (slope_at(x, y) < 0.6).astype(float))
    size = rng.uniform(*style.rock_size, len(rx))
    base = grid.height(rx, ry)
    if water is not None:
        base = np.maximum(base, water)
    _add_rocks(mb, rng, rx, ry, base - 0.25 * size, size, style.rock_color)
    counts["rocks"] = len(rx)
    V, F, C, M = mb.build()
    return Scene(kind, seed, V, F, C, M, config.size_m, water, style.sky, style.haze_m, counts)


# ---------------------------------------------------------------- city

@dataclass(frozen=True)
class CityStyle:
    """Street grid, building and street-furniture sizes of the procedural city."""

    street_m: tuple = (12.0, 22.0)
    """Street widths, metres."""
    block_m: tuple = (38.0, 80.0)
    """Block sides, metres."""
    height_median_m: float = 22.0
    """Median building height; heights are log-normal (σ 0.65), 6–120 m."""
    park_fraction: float = 0.12
    tower_height_m: tuple = (150.0, 220.0)
    pole_spacing_m: float = 30.0
    pole_height_m: float = 10.0
    wire_m: float = 0.05
    """Wire thickness: thinner than any ray probe's spacing; the swept sphere still hits it."""


BUILDING_COLORS = np.array([[0.72, 0.68, 0.60], [0.62, 0.38, 0.30], [0.55, 0.62, 0.70],
                            [0.85, 0.84, 0.80], [0.45, 0.47, 0.50], [0.78, 0.70, 0.52]])


def _bars(a: np.ndarray, b: np.ndarray, width: float) -> np.ndarray:
    """Thin square bars (wires) from points a to b: unit boxes mapped onto each segment."""
    d = b - a
    length = np.linalg.norm(d, axis=1)
    u = d / length[:, None]
    side = np.cross(u, [0.0, 0.0, 1.0])
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    up = np.cross(side, u)
    # unit box x→side (width), y→up (width), z→along (length): det > 0 keeps winding
    A = np.stack([side * width, up * width, u * length[:, None]], 2)
    if np.linalg.det(A[0]) < 0:
        A[:, :, 0] *= -1
    return _instances(BOX, A, a)


def _city(seed: int, config: SceneConfig, style: CityStyle = CityStyle()) -> Scene:
    rng = np.random.default_rng([scene_type_id("city"), seed])
    half = config.size_m / 2
    mb = _MeshBuilder()
    big = SKIRT_M if config.skirt else half  # the street level runs on to the horizon
    quad = np.array([[-big, -big, 0], [big, -big, 0], [big, big, 0], [-big, big, 0]], float)
    mb.add_indexed(quad, [[0, 1, 2], [0, 2, 3]], np.tile([0.26, 0.26, 0.28], (4, 1)), ROAD)

    def lines():
        edges, pos = [], -half + rng.uniform(0, 10)
        while pos < half:
            street = rng.uniform(*style.street_m)
            block = rng.uniform(*style.block_m)
            edges.append((pos + street, min(pos + street + block, half)))
            pos += street + block
        return [(a, b) for a, b in edges if b - a > 15]

    xs, ys = lines(), lines()
    blocks = [(x0, x1, y0, y1) for x0, x1 in xs for y0, y1 in ys]
    centre = min(range(len(blocks)), key=lambda i: abs(sum(blocks[i][:2])) + abs(sum(blocks[i][2:])))
    boxes = []  # (cx, cy, z0, sx, sy, h, material, colour, yaw)
    park_trees = []
    for i, (x0, x1, y0, y1) in enumerate(blocks):
        kerb = 0.2
        boxes.append(((x0 + x1) / 2, (y0 + y1) / 2, 0.0, x1 - x0, y1 - y0, kerb, ROAD, (0.55, 0.55, 0.53), 0.0))
        if i == centre:  # the tower: shaft, pod, antenna
            H = rng.uniform(*style.tower_height_m)
            cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
            grey = (0.75, 0.75, 0.76)
            boxes += [(cx, cy, kerb, 9.0, 9.0, H, BUILDING, grey, 0.0),
                      (cx, cy, 0.75 * H, 24.0, 24.0, 12.0, BUILDING, (0.55, 0.60, 0.66), 0.3),
                      (cx, cy, kerb + H, 1.5, 1.5, 40.0, METAL, (0.8, 0.2, 0.2), 0.0)]
            continue
        if rng.random() < style.park_fraction:
            boxes.append(((x0 + x1) / 2, (y0 + y1) / 2, kerb, x1 - x0 - 4, y1 - y0 - 4, 0.05, ROAD, (0.30, 0.48, 0.20), 0.0))
            n = int(rng.integers(4, 14))
            park_trees += [(rng.uniform(x0 + 4, x1 - 4), rng.uniform(y0 + 4, y1 - 4)) for _ in range(n)]
            continue
        nx, ny = int(rng.integers(1, 3 + (x1 - x0 > 60))), int(rng.integers(1, 3 + (y1 - y0 > 60)))
        wx, wy = (x1 - x0) / nx, (y1 - y0) / ny
        for a in range(nx):
            for b in range(ny):
                setback = rng.uniform(1.5, 4.0)
                sx, sy = wx - 2 * setback, wy - 2 * setback
                h = float(np.clip(style.height_median_m * np.exp(0.65 * rng.normal()), 6, 120))
                cx, cy = x0 + (a + 0.5) * wx, y0 + (b + 0.5) * wy
                col = tuple(BUILDING_COLORS[rng.integers(len(BUILDING_COLORS))] * rng.uniform(0.85, 1.1))
                boxes.append((cx, cy, kerb, sx, sy, h, BUILDING, col, 0.0))
                if h > 35 and rng.random() < 0.5:  # a setback tier
                    boxes.append((cx, cy, kerb + h, 0.6 * sx, 0.6 * sy, rng.uniform(0.2, 0.5) * h, BUILDING, col, 0.0))
    b = np.array([bx[:6] for bx in boxes], float)
    mats = np.array([bx[6] for bx in boxes])
    cols = np.array([bx[7] for bx in boxes], float)
    yaw = np.array([bx[8] for bx in boxes], float)
    tris = _instances(BOX, _yaw_scale(yaw, b[:, 3:6]), b[:, :3])
    face_cols = np.repeat(cols, 12, 0).reshape(len(b), 12, 3)
    roof = (BOX[0][BOX[1]][:, :, 2].min(1) > 0.5)  # faces of the box's top
    face_cols[:, roof] *= 0.8
    for m in np.unique(mats):
        sel = mats == m
        mb.add_triangles(tris.reshape(len(b), 12, 3, 3)[sel].reshape(-1, 3, 3), face_cols[sel].reshape(-1, 3), int(m))
    # poles along the streets, and two wires between neighbouring poles
    poles, wires = [], []
    for edges, axis in ((xs, 0), (ys, 1)):
        for lo_edge, _ in edges:
            line = lo_edge - 2.0  # 2 m before the block: the pavement side of the street
            t = np.arange(-half + 5, half - 5, style.pole_spacing_m * (1 + 0.2 * rng.random()))
            if rng.random() < 0.35 or len(t) < 2:
                continue  # not every street has overhead wires
            pts = np.c_[t, np.full(len(t), line)] if axis == 1 else np.c_[np.full(len(t), line), t]
            poles.append(pts)
            top = style.pole_height_m - 0.5
            for off in (-0.4, 0.4):
                shift = np.array([off, 0.0]) if axis == 0 else np.array([0.0, off])
                a = np.c_[pts[:-1] + shift, np.full(len(pts) - 1, top)]
                bb = np.c_[pts[1:] + shift, np.full(len(pts) - 1, top - 0.3)]
                wires.append((a, bb))
    counts = {"buildings": int((mats == BUILDING).sum()), "blocks": len(blocks)}
    if poles:
        p = np.concatenate(poles)
        tris = _instances(BOX, _yaw_scale(np.zeros(len(p)), np.tile([0.3, 0.3, style.pole_height_m], (len(p), 1))),
                          np.c_[p, np.zeros(len(p))])
        mb.add_triangles(tris, np.tile([0.35, 0.33, 0.30], (len(tris), 1)), METAL)
        a = np.concatenate([w[0] for w in wires])
        bb = np.concatenate([w[1] for w in wires])
        tris = _bars(a, bb, style.wire_m)
        mb.add_triangles(tris, np.tile([0.08, 0.08, 0.08], (len(tris), 1)), METAL)
        counts.update(poles=len(p), wires=len(a))
    if park_trees:
        pt = np.array(park_trees)
        _add_trees(mb, rng, pt[:, 0], pt[:, 1], np.full(len(pt), 0.25), rng.uniform(7, 16, len(pt)),
                   "broadleaf", (0.18, 0.36, 0.14))
        counts["trees"] = len(pt)
    V, F, C, M = mb.build()
    return Scene("city", seed, V, F, C, M, config.size_m, None, ((0.82, 0.86, 0.92), (0.38, 0.55, 0.85)), 1100.0, counts)


def make_scene(kind: str, seed: int, config: SceneConfig | None = None) -> Scene:
    """The scene of this kind and seed (a pure function of its arguments)."""
    config = config or SceneConfig()
    if kind == "city":
        return _city(seed, config)
    if kind not in STYLES:
        raise ValueError(f"unknown scene kind {kind!r}; one of {', '.join(SCENE_TYPES)}")
    return _natural(kind, seed, config)


def load_scene_file(path, kind: str = "file", seed: int = 0, z_up: bool = True) -> Scene:
    """A pre-generated mesh (e.g. an InfiniGen or Blender export: .ply, .obj, .glb) as a
    Scene, with its vertex colours when it has them. Never generated here: loaded only."""
    import trimesh

    mesh = trimesh.load(path, force="mesh", process=False)  # keep unshared vertices (flat colours)
    V = np.asarray(mesh.vertices, np.float32)
    if not z_up:  # glTF and many exports are y-up
        V = V[:, [0, 2, 1]] * np.array([1, -1, 1], np.float32)
    F = np.asarray(mesh.faces, np.int32)
    if not z_up:
        F = F[:, ::-1].copy()
    try:
        visual = mesh.visual.to_color() if mesh.visual.kind == "texture" else mesh.visual
        C = np.asarray(visual.vertex_colors[:, :3], np.float32) / 255.0
    except Exception:  # noqa: BLE001 - no usable colours: grey
        C = np.full((len(V), 3), 0.6, np.float32)
    if len(C) != len(V):
        C = np.full((len(V), 3), 0.6, np.float32)
    size = float(np.ptp(V[:, :2], axis=0).max())
    return Scene(kind, seed, V, F, C, np.zeros(len(F), np.uint8), size)
