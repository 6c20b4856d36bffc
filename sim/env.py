"""The closed-loop flight environment: a ``gymnasium.Env`` over the procedural scenes.

One ``step`` is one 3-fps image frame: the action is the policy's next five local motions
(``sim.policy``: (5, 6) ``vx vy vz wx wy wz`` in the current camera's frame, normalised
units), applied one per 15-fps step through ``poses.path.integrate`` with the SPEC's
scale (FPV 1.0, non-FPV 0.5 metres per unit; rotations are not scaled). Every step's
segment is checked with the swept sphere (``sim.collision``); the first contact ends the
episode (``terminated``), the episode length truncates it. The reward is always 0: this
environment measures policies, it does not train them.

Observation (every 3-fps frame; ``sim.policy`` is the contract):

- ``image`` (H, W, 3) uint8 and ``depth`` (H, W) float32 metres along the optical axis;
- ``position`` (3,) and ``quat`` (4,) camera→world (w, x, y, z), relative to the
  episode's first pose (``poses.path.relative_to_first``), positions in the same
  normalised units as the motions (metres / metres-per-unit), so a policy trained on the
  final manifest sees the units it was trained on;
- ``step``: 15-fps steps since ``reset``; ``fpv``: 1 when the drone flies FPV, else 0.

Scenes and starts: ``reset(options={"scene": "forest-1000003", "start": 2})`` flies that
scene from its start #2 (``"scene"`` may also be a ``Scene``, e.g. a loaded scene file,
and ``"pose"`` an explicit ``(centre, quat)`` start). Starts come from rejection sampling of free space, seeded by
(scene, start index): every policy evaluated on ("forest-1000003", 2) starts from the same
pose. Without options, ``reset(seed=s)`` draws a scene of the configured split and a
start from ``np_random``. A scene from the other split is refused (training and
evaluation seeds are disjoint: ``sim.scenes.split_of``).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from poses import FPS
from poses.path import integrate, relative_to_first
from poses.quaternion import from_matrix, to_matrix
from sim.collision import DRONE_RADIUS_M, SweptSphereCollider
from sim.paths import look_rotation
from sim.policy import MOTIONS_PER_FRAME
from sim.render import ShadingConfig, SceneRenderer, make_camera
from sim.scenes import SCENE_TYPE_IDS, SCENE_TYPES, Scene, SceneConfig, SceneId, make_scene, scene_ids

IMAGE_FPS = 3
"""Images per second (5 motions per image)."""
METRES_PER_UNIT = {True: 1.0, False: 0.5}
"""The SPEC's scale from normalised units to metres per 15-fps frame (FPV, non-FPV)."""


@dataclass
class StartConfig:
    """Where an episode may start: rejection sampling of free space."""

    altitude_m: tuple = (4.0, 35.0)
    """Height above whatever is below (ground, water, roof, tree top), metres."""
    pitch_deg: tuple = (-40.0, -10.0)
    """Camera pitch at the start (negative: looking down); roll is 0, yaw uniform. The
    training flights' range (``pipeline synth`` starts every flight from this same
    sampler; its cameras look ≈ 25° down): an evaluation start looks like a training
    flight's first frame. Before issue 19 it was 0–20° down (the issue-13 run's eval110 report, in git history),
    from where the training set's mean motion climbed away from everything."""
    clear_ahead_m: float = 20.0
    """Free distance along the optical axis and 15° to either side of it."""
    clear_side_m: float = 4.0
    """Free distance to the left and right."""
    clear_above_m: float = 4.0
    clear_below_m: float = 3.0
    clearance_m: float = 1.0
    """Radius of the ball around the start that must be free (exact, python-fcl)."""
    spawn_fraction: float = 0.5
    """Starts lie in the central square of this fraction of the scene's side (a 10-s
    flight stays over the scene)."""
    max_tries: int = 3000


@dataclass
class EnvConfig:
    """Everything that defines an episode besides the policy."""

    split: str = "eval"
    """"eval" or "train": which scene seeds ``reset`` may fly (disjoint ranges)."""
    kinds: tuple = SCENE_TYPES
    """Scene kinds ``reset`` draws from when no scene is given."""
    scenes: int = 110
    """Size of the scene pool ``reset`` draws from (``sim.scenes.scene_ids``)."""
    seconds: float = 10.0
    """Episode length; the paper flies 10 s (30 frames, 150 motions) and 20 s."""
    fpv: bool = False
    resolution: str = "168x294"
    """Image size (H×W): the paper renders 225×400, the release 168×294."""
    hfov_deg: float | None = None
    """Horizontal field of view; None: the release's lens (FPV 112.6°, non-FPV 73.7°)."""
    radius_m: float = DRONE_RADIUS_M
    """Radius of the drone's collision sphere."""
    metres_per_unit: float | None = None
    """Metres per normalised motion unit; None: the SPEC's (FPV 1.0, non-FPV 0.5)."""
    max_translation: float = 5.0
    """Action bound on each translation component, units per step (mean speed is 1)."""
    max_rotation: float = 0.5
    """Action bound on each rotation component, radians per step (7.5 rad/s)."""
    backend: str = "embree"
    """"embree" (default) or "blender": RGB by Cycles in a worker process (``sim.blender``;
    depth stays the Embree ray cast); unavailable without ``bpy``, with a message."""
    blender_samples: int = 1
    """Cycles samples per pixel (1–4; no denoiser)."""
    blender_threads: int = 1
    scene: SceneConfig = field(default_factory=SceneConfig)
    start: StartConfig = field(default_factory=StartConfig)
    shading: ShadingConfig = field(default_factory=ShadingConfig)

    @property
    def scale(self) -> float:
        return self.metres_per_unit if self.metres_per_unit is not None else METRES_PER_UNIT[bool(self.fpv)]

    @property
    def max_steps(self) -> int:
        return int(round(self.seconds * FPS))


@dataclass
class World:
    """A scene with its renderer and collider (built once, shared by every episode on it)."""

    scene: Scene
    renderer: SceneRenderer
    collider: SweptSphereCollider


_WORLDS: dict = {}
_WORLD_CACHE_SIZE = 2


def load_world(scene_id: SceneId, scene_config: SceneConfig | None = None, shading: ShadingConfig | None = None,
               radius_m: float = DRONE_RADIUS_M) -> World:
    """The world of a scene id, from a small per-process cache (a scene, its Embree scene
    and fcl BVH take ≈ 1 s to build; evaluation flies many starts per scene)."""
    scene_config = scene_config or SceneConfig()
    shading = shading or ShadingConfig()
    key = (scene_id.kind, scene_id.seed, repr(scene_config), repr(shading), radius_m)
    if key in _WORLDS:
        _WORLDS[key] = _WORLDS.pop(key)  # most recently used last
        return _WORLDS[key]
    scene = make_scene(scene_id.kind, scene_id.seed, scene_config)
    world = World(scene, SceneRenderer(scene, shading=shading), SweptSphereCollider(scene.vertices, scene.faces, radius_m))
    _WORLDS[key] = world
    while len(_WORLDS) > _WORLD_CACHE_SIZE:
        _WORLDS.pop(next(iter(_WORLDS)))
    return world


def pose_from_angles(center, yaw_rad: float, pitch_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """(centre, camera→world quaternion) of a level camera at this yaw and pitch."""
    forward = np.array([np.cos(pitch_rad) * np.cos(yaw_rad), np.cos(pitch_rad) * np.sin(yaw_rad), np.sin(pitch_rad)])
    return np.asarray(center, float), from_matrix(look_rotation(forward))


def free_along(world: World, center: np.ndarray, dirs: np.ndarray, need: np.ndarray) -> bool:
    """Every ray free for its distance, and no ray starts inside a closed object (the
    first face it meets would be seen from behind)."""
    hits = world.renderer.cast(np.broadcast_to(center, dirs.shape), dirs)
    if np.any(hits.t < need):
        return False
    facing = (hits.normal * dirs).sum(1)
    return not np.any(hits.hit & (facing > 0))


def sample_start(world: World, rng: np.random.Generator, config: StartConfig | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """A free start pose by rejection sampling: (centre, camera→world quat, tries used).

    A candidate is a point at a random altitude above the highest surface below it, a
    random yaw and a slight downward pitch; it is kept when rays find it clear ahead (on
    the optical axis and 15° either side), to both sides, above and below, none of them
    from inside an object, and a ball of ``clearance_m`` around it is free."""
    config = config or StartConfig()
    scene = world.scene
    half = config.spawn_fraction * scene.size_m / 2
    top = float(scene.vertices[:, 2].max()) + 10.0
    for tries in range(1, config.max_tries + 1):
        x, y = rng.uniform(-half, half, 2)
        down = world.renderer.cast(np.array([[x, y, top]], np.float32), np.array([[0, 0, -1]], np.float32))
        if not down.hit[0]:
            continue
        z = top - float(down.t[0]) + rng.uniform(*config.altitude_m)
        yaw = rng.uniform(0, 2 * np.pi)
        pitch = np.radians(rng.uniform(*config.pitch_deg))
        center, quat = pose_from_angles([x, y, z], yaw, pitch)
        R = to_matrix(quat)
        right, down_axis, forward = R[:, 0], R[:, 1], R[:, 2]
        c15, s15 = np.cos(np.radians(15)), np.sin(np.radians(15))
        dirs = np.array([forward, c15 * forward + s15 * right, c15 * forward - s15 * right,
                         right, -right, [0, 0, 1.0], [0, 0, -1.0]])
        need = np.array([config.clear_ahead_m] * 3 + [config.clear_side_m] * 2 + [config.clear_above_m, config.clear_below_m])
        if not free_along(world, center, dirs, need):
            continue
        if world.collider.sphere_hits(center, config.clearance_m):
            continue
        return center, quat, tries
    raise RuntimeError(f"no free start in {scene.kind}-{scene.seed} after {config.max_tries} tries")


def start_rng(scene_id: SceneId, start: int, fpv: bool) -> np.random.Generator:
    """The generator of start #``start`` on a scene: a pure function of its arguments."""
    kind = SCENE_TYPE_IDS.get(scene_id.kind, 97)  # fixed per type: a new type changes no other's starts
    return np.random.default_rng([scene_id.seed, kind, int(start), int(bool(fpv)), 0x5EED])


class DroneEnv(gym.Env):
    """Fly a camera drone through a procedural scene; see the module docstring."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": IMAGE_FPS}

    def __init__(self, config: EnvConfig | None = None, render_mode: str | None = None):
        self.config = config or EnvConfig()
        if self.config.split not in ("train", "eval"):
            raise ValueError(f"split must be 'train' or 'eval', got {self.config.split!r}")
        if self.config.backend not in ("embree", "blender"):
            raise ValueError(f"backend must be 'embree' or 'blender', got {self.config.backend!r}")
        if self.config.backend == "blender":
            from sim.blender import blender_status

            status = blender_status()
            if status:
                raise RuntimeError(status)
        self._blender = None
        self._blender_scene = None
        self.render_mode = render_mode
        self.camera = make_camera(self.config.resolution, self.config.fpv, self.config.hfov_deg)
        H, W = self.camera.height, self.camera.width
        far = self.config.shading.far_m
        self.observation_space = spaces.Dict({
            "image": spaces.Box(0, 255, (H, W, 3), np.uint8),
            "depth": spaces.Box(0.0, far, (H, W), np.float32),
            "position": spaces.Box(-1e7, 1e7, (3,), np.float64),
            "quat": spaces.Box(-1.0, 1.0, (4,), np.float64),
            "step": spaces.Box(0, self.config.max_steps, (), np.int64),
            "fpv": spaces.Discrete(2),
        })
        bound = np.array([self.config.max_translation] * 3 + [self.config.max_rotation] * 3, np.float32)
        bound = np.broadcast_to(bound, (MOTIONS_PER_FRAME, 6))
        self.action_space = spaces.Box(-bound, bound, dtype=np.float32)
        self.world: World | None = None
        self.scene_id: SceneId | None = None
        self.start_index: int | None = None
        self._centers: list[np.ndarray] = []
        self._quats: list[np.ndarray] = []
        self._steps = 0
        self._done = True
        self.collision: dict | None = None
        self._last_image = None

    # -- gymnasium API

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        scene = options.get("scene")
        if scene is None:
            pool = scene_ids(self.config.split, self.config.scenes, self.config.kinds)
            scene = pool[int(self.np_random.integers(len(pool)))]
        if isinstance(scene, World):  # a prepared world (a scene with an obstacle placed: sim.starts)
            self.world, scene = scene, scene.scene.id
        elif isinstance(scene, Scene):  # a given mesh (a loaded scene file, a test wall)
            given, scene = scene, scene.id
            self.world = World(given, SceneRenderer(given, shading=self.config.shading),
                               SweptSphereCollider(given.vertices, given.faces, self.config.radius_m))
        else:
            scene = scene if isinstance(scene, SceneId) else SceneId.parse(scene)
            if scene.kind in SCENE_TYPES and scene.split != self.config.split:
                raise ValueError(f"scene {scene} belongs to the {scene.split} split, this environment flies "
                                 f"{self.config.split} scenes (the seed ranges are disjoint on purpose)")
            self.world = load_world(scene, self.config.scene, self.config.shading, self.config.radius_m)
        start = options.get("start")
        start = int(self.np_random.integers(2**31)) if start is None else int(start)
        self.scene_id, self.start_index = scene, start
        if "pose" in options:  # an explicit start (tests, replays): (centre, camera→world quat)
            center, quat = (np.asarray(a, float) for a in options["pose"])
            tries = 0
        else:
            center, quat, tries = sample_start(self.world, start_rng(scene, start, self.config.fpv), self.config.start)
        self._centers, self._quats = [center], [quat / np.linalg.norm(quat)]
        self._steps, self._done, self.collision = 0, False, None
        return self._observe(), self._info(start_tries=tries)

    def step(self, action):
        if self._done:
            raise RuntimeError("the episode has ended: call reset()")
        motions = np.asarray(action, float).reshape(MOTIONS_PER_FRAME, 6)
        motions = np.clip(motions, self.action_space.low, self.action_space.high)
        scale = self.config.scale
        terminated = truncated = False
        for v, w in zip(motions[:, :3] * scale, motions[:, 3:]):
            a, q = self._centers[-1], self._quats[-1]
            path, quats = integrate(a, q, v[None], w[None])
            b = path[1]
            self._steps += 1
            contact = self.world.collider.first_contact(a, b)
            if contact is not None:
                self.collision = {"step": self._steps, "fraction": contact.fraction,
                                  "center": contact.center.tolist()}
                terminated = True
                break
            self._centers.append(b)
            self._quats.append(quats[1])
            if self._steps >= self.config.max_steps:
                truncated = True
                break
        self._done = terminated or truncated
        return self._observe(), 0.0, terminated, truncated, self._info()

    def render(self):
        return self._last_image

    def close(self):
        if self._blender is not None:
            self._blender.close()
            self._blender = None

    # -- what evaluation reads

    def trajectory(self) -> tuple[np.ndarray, np.ndarray]:
        """The flown 15-fps path in world coordinates: centres (N, 3) m, camera→world quats (N, 4).
        It ends at the last collision-free pose."""
        return np.array(self._centers), np.array(self._quats)

    def _observe(self) -> dict:
        center, quat = self._centers[-1], self._quats[-1]
        R = to_matrix(quat)
        image, depth = self.world.renderer.render(R, center, self.camera)
        if self.config.backend == "blender":
            if self._blender_scene is not self.world.scene:  # one Blender worker per scene
                from sim.blender import BlenderRenderer

                self.close()
                self._blender = BlenderRenderer(self.world.scene, self.config.blender_samples,
                                                self.config.blender_threads, self.config.shading.sun)
                self._blender_scene = self.world.scene
            image = self._blender.render(R, center, self.camera)
        self._last_image = image
        positions, quats = relative_to_first(np.array([self._centers[0], center]), np.array([self._quats[0], quat]))
        return {"image": image, "depth": depth,
                "position": positions[-1] / self.config.scale,
                "quat": np.clip(quats[-1], -1.0, 1.0),
                "step": np.array(self._steps, np.int64), "fpv": int(bool(self.config.fpv))}

    def _info(self, **extra) -> dict:
        return {"scene": str(self.scene_id), "start": self.start_index, "steps": self._steps,
                "center_m": self._centers[-1].copy(), "collision": self.collision, **extra}

    def describe(self) -> dict:
        """The configuration as plain data (for reports)."""
        return json_safe(asdict(self.config))


def json_safe(value):
    """Plain JSON data: numpy scalars and arrays as Python values, NaN and inf as None."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value
