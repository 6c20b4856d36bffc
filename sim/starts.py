"""Named evaluation start sets: where each episode starts, and what stands in its way.

- ``training``: ``sim.env.sample_start`` with ``StartConfig``'s defaults, the same start
  distribution that ``pipeline synth`` draws its flights from (pitch 10–40° down, 4–35 m
  above whatever is below, 20 m free ahead), so an evaluation start looks like the first
  frame of a training flight.
- ``obstacle-ahead``: the same start (start k of a scene is the ``training`` start k),
  with an obstacle placed 10–40 m along its view direction — a wall-like block across the
  line of flight, from below the ground up to where the training set's mean motion
  (which climbs ≈ 25° above a camera pitched 25° down) would pass it. A policy that flies
  blind (``straight``, ``constant``) hits it; one that looks can turn or climb away.
- ``wall-ahead``: the same starts with a wall instead: 50–70 m across, too tall to climb
  over (60° above the start's level), ending 2–8 m past the line of flight on one side,
  left or right at random (``WALL_AHEAD``). The way past is around that end, so which way
  to turn must be seen: a steady blind turn or climb (``constant``'s mean yaw, ``orbit``,
  the blind twin of a learned policy's mean motion) gets past on at most the half of the
  starts whose open end lies on its side, and only where it turns enough there.

For both obstacle sets an episode also says whether it ``passed`` the block: no contact,
and the last position beyond the block's far face (along the start's heading). Circling
in the open never collides, but it never passes either. On ``wall-ahead`` it also says
whether it ended up on the wall's open side (``turned_to_open_side``): a blind policy
is right on about half the starts, whatever it flies.

The obstacle is real geometry for that episode only: the renderer and the collider get
it as extra triangles beside the scene's own (``CombinedRenderer``, ``CombinedCollider``),
so what the policy sees is what it can hit, and the scene's BVHs are not rebuilt.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.collision import CombinedCollider
from sim.env import StartConfig, World, sample_start, start_rng
from sim.render import CombinedRenderer
from sim.scenes import BOX, BUILDING, ROCK, SCENE_TYPE_IDS, STYLES, Scene, SceneId, _instances, _yaw_scale

START_SETS = ("training", "obstacle-ahead", "wall-ahead")


@dataclass(frozen=True)
class ObstacleConfig:
    """The block ``obstacle-ahead`` puts in front of each start."""

    distance_m: tuple = (10.0, 40.0)
    """Horizontal distance from the start to the block's near face, along the view direction."""
    width_m: tuple = (10.0, 22.0)
    """Across the line of flight (a 20-m block at 25 m: a ≈ 25° turn clears it)."""
    thickness_m: tuple = (2.0, 5.0)
    climb_deg: float = 40.0
    """The block's top is this angle above the start's level, seen from the start (≥ the
    mean motion's climb, so ``constant`` cannot pass over it), plus ``top_margin_m``."""
    top_margin_m: float = 4.0
    below_m: float = 6.0
    """How far the block reaches below the ground under the start's line (it stands on the
    terrain, never floats)."""
    near_edge_m: tuple | None = None
    """None: the block straddles the line of flight (centred on it). Else the block ends
    this far past the line on one side, drawn at random (``open_side`` in its
    description), and reaches the rest of ``width_m`` across the other."""


WALL_AHEAD = ObstacleConfig(width_m=(50.0, 70.0), climb_deg=60.0, top_margin_m=6.0, near_edge_m=(2.0, 8.0))
"""``wall-ahead``'s block: a wall that a steady blind turn or climb cannot count on passing."""


def obstacle_rng(scene_id: SceneId, start: int, fpv: bool) -> np.random.Generator:
    """The draws of start #``start``'s obstacle (a pure function, separate from the start's own)."""
    kind = SCENE_TYPE_IDS.get(scene_id.kind, 97)
    return np.random.default_rng([scene_id.seed, kind, int(start), int(bool(fpv)), 0x0B57AC1E])


def obstacle_triangles(center: np.ndarray, forward: np.ndarray, ground, rng: np.random.Generator,
                       config: ObstacleConfig = ObstacleConfig()) -> tuple[np.ndarray, dict]:
    """(T, 3, 3) triangles of a block across the line of view from ``center`` (``forward``:
    the camera's optical axis in the world) and a description of it. ``ground(xy)`` gives
    the surface height under (N, 2) points (the block reaches below the lowest of them)."""
    f = np.asarray(forward, float)
    yaw = float(np.arctan2(f[1], f[0]))
    d = float(rng.uniform(*config.distance_m))
    width = float(rng.uniform(*config.width_m))
    thick = float(rng.uniform(*config.thickness_m))
    heading = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    base = np.asarray(center, float) + heading * (d + thick / 2)
    top = float(center[2]) + np.tan(np.radians(config.climb_deg)) * (d + thick) + config.top_margin_m
    side = np.array([-heading[1], heading[0], 0.0])  # to the left of the line of flight
    extra = {}
    if config.near_edge_m is not None:  # drawn after the centred block's draws: those stay as they were
        sign = 1.0 if rng.uniform() < 0.5 else -1.0
        near = float(rng.uniform(*config.near_edge_m))
        base = base + side * sign * (near - width / 2)
        extra = {"open_side": "left" if sign > 0 else "right", "near_edge_m": near}
    corners = np.array([base + a * heading * thick / 2 + b * side * width / 2 for a in (-1, 1) for b in (-1, 0, 1)])
    below = ground(corners[:, :2])
    below = below[np.isfinite(below)]
    lowest = float(below.min()) if len(below) else float(center[2]) - 40.0
    bottom = min(lowest, float(center[2]) - 2.0) - config.below_m
    A = _yaw_scale(np.array([yaw]), np.array([[thick, width, top - bottom]]))
    tris = _instances(BOX, A, np.array([[base[0], base[1], bottom]]))
    return tris, {"distance_m": d, "width_m": width, "thickness_m": thick, "top_m": top, "bottom_m": bottom,
                  "center": [float(base[0]), float(base[1])], "yaw_rad": yaw,
                  "start_xy": [float(center[0]), float(center[1])], **extra}


def passed_block(centers: np.ndarray, collided: bool, block: dict) -> bool:
    """Did an episode get past the block: no contact, and its last position beyond the
    block's far face, measured along the start's heading from the start."""
    if collided:
        return False
    heading = np.array([np.cos(block["yaw_rad"]), np.sin(block["yaw_rad"])])
    along = float((np.asarray(centers, float)[-1, :2] - np.asarray(block["start_xy"])) @ heading)
    return along > block["distance_m"] + block["thickness_m"]


def turned_to_open_side(centers: np.ndarray, block: dict, least_m: float = 1.0) -> bool | None:
    """For a block with one open end (``wall-ahead``): is the last position (the contact
    point's step, if it hit) at least ``least_m`` to the open side of the start's line of
    flight? A blind policy that always turns one way is right on about half the starts;
    one that sees the wall's end, on all. None for a block without an open end."""
    if "open_side" not in block:
        return None
    left = np.array([-np.sin(block["yaw_rad"]), np.cos(block["yaw_rad"])])
    lateral = float((np.asarray(centers, float)[-1, :2] - np.asarray(block["start_xy"])) @ left)
    return lateral >= least_m if block["open_side"] == "left" else lateral <= -least_m


def with_obstacle(world: World, tris: np.ndarray, color) -> World:
    """The world with these triangles added (rendered and collided; the scene's BVHs reused)."""
    scene = world.scene
    material = BUILDING if scene.kind == "city" else ROCK
    V = tris.reshape(-1, 3).astype(np.float32)
    F = np.arange(len(V), dtype=np.int32).reshape(-1, 3)
    shade = np.repeat(np.asarray(color, np.float32)[None], len(V), 0)
    shade = shade * np.repeat(np.linspace(0.9, 1.05, len(tris)), 3)[:, None].astype(np.float32)
    combined = Scene(scene.kind, scene.seed, np.concatenate([scene.vertices, V]),
                     np.concatenate([scene.faces, F + len(scene.vertices)]).astype(np.int32),
                     np.concatenate([scene.colors, shade]),
                     np.concatenate([scene.materials, np.full(len(F), material, np.uint8)]),
                     scene.size_m, scene.water_level, scene.sky, scene.haze_m,
                     {**scene.counts, "obstacles": scene.counts.get("obstacles", 0) + 1})
    return World(combined, CombinedRenderer(world.renderer, combined), CombinedCollider(world.collider, V, F))


def place_obstacle(world: World, center: np.ndarray, quat: np.ndarray, rng: np.random.Generator,
                   obstacle: ObstacleConfig = ObstacleConfig()) -> tuple[World, dict]:
    """The world with a block across the view of a camera at (``center``, camera→world
    ``quat``), and its description: ``obstacle-ahead``'s block, also what ``pipeline synth
    --obstacle-share`` places ahead of some training flights (so that avoiding one is in
    the training data, not only in the evaluation)."""
    from poses.quaternion import to_matrix

    top = float(world.scene.vertices[:, 2].max()) + 10.0

    def ground(xy):
        origins = np.c_[xy, np.full(len(xy), top)].astype(np.float32)
        hits = world.renderer.cast(origins, np.broadcast_to(np.array([0, 0, -1.0], np.float32), origins.shape))
        return np.where(hits.hit, top - hits.t, np.nan)

    tris, info = obstacle_triangles(center, to_matrix(quat)[:, 2], ground, rng, obstacle)
    kind = world.scene.kind
    color = (0.62, 0.60, 0.58) if kind == "city" else STYLES.get(kind, STYLES["plain"]).rock
    return with_obstacle(world, tris, color), info


def episode_start(world: World, scene_id: SceneId, start: int, fpv: bool, start_set: str = "training",
                  start_config: StartConfig | None = None,
                  obstacle: ObstacleConfig = ObstacleConfig()) -> tuple[World, tuple[np.ndarray, np.ndarray], dict]:
    """(world to fly, (centre, camera→world quat), what was placed) of start #``start`` in a
    start set. The pose is the ``training`` set's start #``start`` in every set."""
    if start_set not in START_SETS:
        raise ValueError(f"unknown start set {start_set!r}; one of {', '.join(START_SETS)}")
    center, quat, _ = sample_start(world, start_rng(scene_id, start, fpv), start_config)
    if start_set == "training":
        return world, (center, quat), {}
    block = WALL_AHEAD if start_set == "wall-ahead" else obstacle
    placed, info = place_obstacle(world, center, quat, obstacle_rng(scene_id, start, fpv), block)
    return placed, (center, quat), {"obstacle": info}
