"""A synthetic training set: cinematic flights through training-only scenes, written as
the final manifest (``WORKDIR/dataset``, ``dataset.export``), ground-truth poses.

    pipeline synth --flights 1000 --workdir W [--seed S] [--seconds 10] [--jobs 2]

Why: the scraped pipeline needs hours of video and COLMAP; a synthetic set with exact
poses trains and tests the model half in minutes, and ``pipeline train`` reads it like
any pipeline output (same columns, ``source = "synthetic"``).

Flights (speeds and heights of real drone footage; ``FLIGHT_TYPES``):

- ``flyover``: straight-ish at 4–12 m/s, 15–60 m up, camera pitched 10–35° down;
- ``orbit``: 20–70 m around a point on the ground at 3–8 m/s, looking at it;
- ``reveal``: from 3–10 m, climbing 1.5–4 m/s while pitching up from 60° to 5° down;
- ``pan``: near-hover (0.5–1.5 m/s drift) yawing 8–25°/s;
- ``follow_terrain``: 6–14 m/s at 8–25 m over the smoothed surface below;
- ``fpv_dive``: FPV, 12–22 m/s, diving from 40–80 m to 4–10 m, banking into turns.

Every flight is checked along its whole path with the swept sphere at a clearance of 1 m
(a flight that would graze anything is drawn again), then normalised like
``stages/normalize.py``: poses relative to the first frame, scaled to a mean speed of one
unit per 15-fps frame, local motions per ``poses.path.motions``, 3-fps images
(168×294 JPEG) stored by content hash under ``W/media/images/ab/<sha256>.jpg``.

``pipeline synth --via-pipeline`` renders the same flights as mp4s instead
(``render_flight_videos``: the 15-fps path interpolated to the video's frame rate, with
the ground truth of every video frame beside it); ``app/synth_pipeline.py`` sends them
through the stages, which ``sim/`` knows nothing of.

Scenes come from the training seed range only (``sim.scenes.scene_ids("train", …)``), so an
evaluation scene is never in the training set. A flight's folder is keyed by its spec, so
a second run with the same arguments re-uses every flight already written.
"""
from __future__ import annotations

import json
import math
import shutil
import time
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dataset.export import export_dataset, image_info
from dataset.images import DEPTH_SIZE, store_depth, store_jpeg
from dataset.sample import frame_table, normalized_path, unit_scale
from dataset.schema import MOTIONS_PER_IMAGE, VIEW_SCHEMA
from manifests.hashing import sha256_file, sha256_json
from manifests.store import atomic_write_bytes
from poses import FPS
from poses.io import write_tum
from poses.path import interpolate
from poses.quaternion import from_matrix, sign_continuous, to_matrix
from sim.env import StartConfig, World, free_along, json_safe, load_world, sample_start
from sim.paths import look_rotation
from sim.planner import Intent, PlannerConfig, ReactivePlanner
from sim.render import RENDER_VERSION, ShadingConfig, make_camera, parse_resolution
from sim.scenes import SCENE_TYPES, SceneConfig, SceneId, scene_ids
from sim.starts import WALL_AHEAD, ObstacleConfig, place_obstacle, turned_to_open_side

FLIGHT_TYPES = ("flyover", "orbit", "reveal", "pan", "follow_terrain", "street", "fpv_dive")
SYNTH_VERSION = "2"
"""Bump when a flight's path or files change for the same spec (new item keys)."""
PER_IMAGE = MOTIONS_PER_IMAGE
"""15-fps frames per 3-fps image."""


@dataclass
class SynthConfig:
    """What ``synthesize`` renders."""

    flights: int = 1000
    seconds: float = 10.0
    """Length of each flight (the paper's trajectories are ≤ 10 s)."""
    seed: int = 0
    """Picks the training scenes and every flight's random draws."""
    flights_per_scene: int = 10
    """Flights through one scene (a scene, its Embree scene and BVH take ≈ 1 s to build)."""
    kinds: tuple = SCENE_TYPES
    types: tuple = FLIGHT_TYPES
    resolution: str = "168x294"
    """Stored image size (H×W); the release's 168×294."""
    jpeg_quality: int = 95
    depth: bool = True
    """Also store the renderer's depth of every image (``dataset.images.store_depth``): the
    stand-in for Depth-Anything that ``pipeline train --set depth=rendered`` trains on."""
    clearance_m: float = 1.0
    """Radius of the sphere swept along every flight: nothing comes closer."""
    max_speed_ratio: float = 3.0
    """The pipeline's rule: max speed ≤ 3 × mean speed (a flight beyond it is drawn again)."""
    tries: int = 40
    """Draws per flight before the flight type is given up for another."""
    jobs: int = 2
    start: StartConfig = field(default_factory=StartConfig)
    """Where flights start: the evaluation's own start distribution (``sim.env.sample_start``)."""
    obstacle_share: float = 0.0
    """Share of flights with a block placed 10–40 m ahead of their start (``obstacle``,
    the ``obstacle-ahead`` evaluation's block, drawn from the flight's own seed in a
    training scene): the planner must turn or climb past it, so avoiding what stands
    ahead is in the training data and not left to chance. A flight drawn without one is
    the same flight (same folder) as at a share of 0."""
    obstacle: ObstacleConfig = field(default_factory=ObstacleConfig)
    wall_share: float = 0.0
    """Of the flights with something ahead, the share whose block is ``wall``, drawn from
    the flight's own seed: a wall open at one end only, so which way to turn is in the
    training data (the planner sees the open end; a centred block can be passed either way).
    At 0 every blocked flight keeps the centred block (``obstacle``)."""
    wall: ObstacleConfig = field(default_factory=lambda: WALL_AHEAD)
    """The wall: ``wall-ahead``'s (``sim.starts.WALL_AHEAD``), placed in training scenes."""
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    shading: ShadingConfig = field(default_factory=ShadingConfig)
    video_resolution: str = "720x1280"
    """Size (H×W) of the mp4s that ``--via-pipeline`` renders (a 720p upload)."""
    video_fps: int = 30
    """Frame rate of those mp4s (the flight is planned at 15 fps and interpolated)."""
    video_crf: int = 20
    """x264 quality of those mp4s (lower is better; 18–23 is what uploads look like)."""


@dataclass
class Flight:
    """One planned flight: the world path at 15 fps and what it is."""

    kind: str
    centers: np.ndarray
    quats: np.ndarray
    fpv: bool
    params: dict
    avoiding: np.ndarray | None = None
    """(N,) bool: the reactive planner's manoeuvre was active at this step."""
    events: list = field(default_factory=list)
    """The manoeuvres the planner started (step, kind, offsets)."""
    world: World | None = None
    """The world it was planned, checked and is rendered in: the scene's own, or the scene
    with a block placed ahead of its start (``obstacle``)."""
    obstacle: dict | None = None
    """The placed block (``sim.starts.obstacle_triangles``'s description), if any."""


# ---------------------------------------------------------------- camera paths

def _camera(forward: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """Camera→world rotation looking along ``forward`` (level), turned by ``roll`` about it."""
    R = look_rotation(forward)
    if roll:
        c, s = math.cos(roll), math.sin(roll)
        right, down = R[:, 0].copy(), R[:, 1].copy()
        R[:, 0], R[:, 1] = c * right + s * down, -s * right + c * down
    return R


def _dir(yaw, pitch) -> np.ndarray:
    return np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])


def _wobble(rng, t: np.ndarray, amplitude: float, freq=(0.05, 0.25)) -> np.ndarray:
    """A smooth random signal: three low-frequency sines (a pilot's hand is not a robot's)."""
    out = np.zeros_like(t)
    for _ in range(3):
        out += amplitude / 3 * np.sin(2 * np.pi * rng.uniform(*freq) * t + rng.uniform(0, 2 * np.pi))
    return out


SPEEDS_MPS = {"flyover": (6.0, 10.0), "orbit": (5.5, 9.0), "reveal": (5.0, 7.5), "pan": (5.5, 8.5),
              "follow_terrain": (5.5, 8.5), "street": (6.0, 9.5), "fpv_dive": (12.0, 20.0)}
"""Cruise speed of each flight type, m/s. Every flight is normalised to a mean of one unit
per 15-fps frame; these speeds make one unit ≈ the simulator's metres per unit (0.5 m, i.e.
7.5 m/s, non-FPV; 1.0 m, 15 m/s, FPV) within ±50 %, so a motion is flown at the speed
relative to the scene it was seen at (issue 19: a 1-m/s pan was flown 8× too fast)."""


TYPE_WEIGHTS = {"city": {"street": 3.0}, "forest": {"follow_terrain": 3.0}, "plain": {"follow_terrain": 2.0}}
"""Relative odds of a flight type per scene kind (1 otherwise): low flights along city
streets (past poles, across the wires at every cross street) and among the trees of
forests and plains are where a drone has to avoid things."""


def _ground(world: World, x: float, y: float) -> float:
    """Height of the ground (terrain, road, water) below (x, y), under any tree, rock,
    building or pole: what a low flight keeps its height above."""
    from sim.scenes import GROUND, ROAD, WATER

    top = float(world.scene.vertices[:, 2].max()) + 10
    z = top
    for _ in range(6):
        hit = world.renderer.cast(np.array([[x, y, z]], np.float32), np.array([[0, 0, -1.0]], np.float32))
        if not hit.hit[0]:
            return z - top
        z_hit = z - float(hit.t[0])
        if world.scene.materials[hit.prim[0]] in (GROUND, ROAD, WATER):
            return z_hit
        z = z_hit - 0.05
    return z_hit


def _hold(z_target: float, z: float, speed: float, limit_deg: float = 20.0) -> float:
    """Climb angle that closes a height error in about 1.5 s."""
    return float(np.clip(math.atan2(z_target - z, speed * 1.5), -math.radians(limit_deg), math.radians(limit_deg)))


def _inwards(world: World, p: np.ndarray, heading: float, margin_m: float = 45.0) -> float:
    """The heading, turned towards the scene's centre when the drone nears the edge (every
    frame stays over the scene; the horizon skirt is scenery, not a place to fly)."""
    half = world.scene.size_m / 2 - 10.0
    excess = max(abs(p[0]), abs(p[1])) - (half - margin_m)
    if excess <= 0:
        return heading
    home = math.atan2(-p[1], -p[0])
    w = min(1.0, excess / margin_m)
    return heading + w * ((home - heading + math.pi) % (2 * math.pi) - math.pi)


def _blocked_by(world: World, center: np.ndarray, heading: float, climb: float, reach_m: float) -> str:
    """The material (``sim.scenes.MATERIAL_NAMES``) of the nearest surface a small fan of
    rays meets within ``reach_m`` along a direction (axis, ±12° left/right/up/down), or
    "beside" when the capsule was blocked by something off these rays (a wire to one side)."""
    from sim.planner import direction
    from sim.scenes import MATERIAL_NAMES

    d = math.radians(12)
    dirs = np.array([direction(heading + a, climb + b) for a, b in ((0, 0), (d, 0), (-d, 0), (0, d), (0, -d))])
    hits = world.renderer.cast(np.broadcast_to(np.asarray(center, np.float32), dirs.shape), dirs.astype(np.float32))
    if not np.any(hits.hit & (hits.t <= reach_m)):
        return "beside"
    prim = int(hits.prim[int(np.argmin(np.where(hits.hit, hits.t, np.inf)))])
    return MATERIAL_NAMES[int(world.scene.materials[prim])]


def plan_flight(kind: str, world: World, rng: np.random.Generator, seconds: float,
                start=None, planner: PlannerConfig = PlannerConfig(), start_pose=None) -> Flight:
    """A flight of this kind from a start of the evaluation's start distribution
    (``sim.env.sample_start``: the same sampler as every evaluation start; or
    ``start_pose``, a (centre, quat) drawn from it already), planned by the
    reactive planner (``sim.planner``): it turns, climbs or slows for whatever is in its
    way and resumes its intention after. Not yet checked for collisions."""
    n = int(round(seconds * FPS))
    t = np.arange(n) / FPS
    center0, quat0 = start_pose if start_pose is not None else sample_start(world, rng, start or StartConfig())[:2]
    forward = to_matrix(quat0)[:, 2]
    yaw0 = math.atan2(forward[1], forward[0])
    pitch0 = math.asin(float(np.clip(forward[2], -1, 1)))
    z0 = float(center0[2])
    ground0 = _ground(world, center0[0], center0[1])
    lo, hi = SPEEDS_MPS[kind]
    speed = float(rng.uniform(lo, hi))
    p = {"speed": speed, "start_height": z0 - ground0, "start_pitch_deg": math.degrees(pitch0)}
    fpv = kind == "fpv_dive"
    wobble_h = _wobble(rng, t, 0.12)
    wobble_z = _wobble(rng, t, 1.5)
    pitch_wobble = _wobble(rng, t, 0.05)
    yaw_wobble = _wobble(rng, t, 0.06)

    def step_index(state):
        return min(int(round(state.t * FPS)), n - 1)

    if kind in ("flyover", "pan"):
        rate = math.radians(rng.uniform(8, 25)) * float(rng.choice([-1, 1])) if kind == "pan" else 0.0
        p["yaw_rate_deg_s"] = math.degrees(rate)

        def intent(state):
            i = step_index(state)
            heading = yaw0 + wobble_h[i] + rate * state.t
            return Intent(_inwards(world, state.position, heading), _hold(z0 + wobble_z[i], state.position[2], speed),
                          speed)
    elif kind == "orbit":
        radius = float(rng.uniform(25, 60))
        direction_sign = float(rng.choice([-1, 1]))
        target = center0 + forward * radius / max(math.cos(pitch0), 0.2)  # on the start's view ray
        p.update(radius=radius, direction=direction_sign)

        def intent(state):
            i = step_index(state)
            rel = state.position[:2] - target[:2]
            r = float(np.linalg.norm(rel))
            around = math.atan2(rel[1], rel[0]) + direction_sign * math.pi / 2
            steer = direction_sign * float(np.clip((r - radius) / radius, -0.5, 0.5))  # back onto the circle
            return Intent(around + steer, _hold(z0 + wobble_z[i], state.position[2], speed), speed)
    elif kind == "reveal":
        climb = math.radians(rng.uniform(8, 16))
        p["climb_deg"] = math.degrees(climb)

        def intent(state):
            i = step_index(state)
            return Intent(_inwards(world, state.position, yaw0 + wobble_h[i]), climb, speed)
    elif kind in ("follow_terrain", "street"):
        height = float(rng.uniform(4, 9) if kind == "follow_terrain" else rng.uniform(5, 12))
        heading0 = yaw0
        if kind == "street" and world.scene.kind == "city":  # along the street grid's axes
            heading0 = round(yaw0 / (math.pi / 2)) * (math.pi / 2)
        p.update(height=height, heading_deg=math.degrees(heading0))
        wobble = wobble_h * (0.3 if kind == "street" else 1.0)

        def intent(state):
            i = step_index(state)
            ground = _ground(world, state.position[0], state.position[1])
            return Intent(_inwards(world, state.position, heading0 + wobble[i]),
                          _hold(ground + height, state.position[2], speed, 25.0), speed)
    elif kind == "fpv_dive":
        end = float(rng.uniform(4, 8))
        dive = float(rng.uniform(0.4, 0.7))
        turn = math.radians(rng.uniform(10, 40))
        turn_rate = turn * np.sin(2 * np.pi * rng.uniform(0.05, 0.15) * t + rng.uniform(0, 6.3))
        heading_plan = yaw0 + np.cumsum(turn_rate) / FPS
        p.update(end=end, dive=dive, turn=turn)

        def intent(state):
            i = step_index(state)
            s_ = min(1.0, state.t / (dive * seconds))
            ground = _ground(world, state.position[0], state.position[1])
            height = end + (z0 - ground0 - end) * 0.5 * (1 + math.cos(math.pi * s_))
            return Intent(_inwards(world, state.position, heading_plan[i]),
                          _hold(ground + height, state.position[2], speed, 30.0), speed)
    else:
        raise ValueError(f"unknown flight type {kind!r}; one of {', '.join(FLIGHT_TYPES)}")
    plan = ReactivePlanner(world.collider, planner).fly(center0, yaw0, speed, intent, n)
    # the camera: looking where it flies (orbit: at its centre), at the start's pitch first
    from scipy.ndimage import gaussian_filter1d

    # the camera turns smoothly: the planner's rate-limited heading switches its turn rate
    # at once, which a camera (and the Δω metric) should not copy
    heading = gaussian_filter1d(np.unwrap(plan.headings), 3.0, mode="nearest")
    blend = np.clip(t / 1.5, 0, 1)  # from the start's pitch to the type's over 1.5 s
    if kind == "orbit":
        aim = target[None] - plan.centers
        R = [_camera(a) for a in aim]
    else:
        if kind == "reveal":
            s_ = t / max(seconds, 1e-6)
            pitch = pitch0 + (math.radians(-3) - pitch0) * (3 * s_ * s_ - 2 * s_ ** 3)
        elif kind in ("follow_terrain", "street"):
            low = math.radians(rng.uniform(-20, -8))
            pitch = pitch0 + (low - pitch0) * blend + pitch_wobble
        elif kind == "fpv_dive":
            pitch = pitch0 + (plan.climbs - math.radians(12) - pitch0) * blend
        else:
            pitch = pitch0 + pitch_wobble
        yaw = heading + yaw_wobble * blend
        roll = np.zeros(n)
        if kind == "fpv_dive":  # bank into the turn
            rate = np.gradient(heading) * FPS
            roll = gaussian_filter1d(np.clip(rate * plan.speeds / 9.81, -0.6, 0.6), 0.4 * FPS, mode="nearest")
        R = [_camera(_dir(a, b), r) for a, b, r in zip(yaw, pitch, roll)]
    quats = from_matrix(np.array(R))
    flight = Flight(kind, plan.centers, sign_continuous(quats), fpv, {k: float(v) for k, v in p.items()})
    for event in plan.events:  # what it avoided, for synth_report.json
        i = event["step"]
        event["blocked_by"] = _blocked_by(world, plan.centers[i], plan.headings[i], plan.climbs[i],
                                          planner.look_ahead_s * max(plan.speeds[i], 1.0) + planner.clearance_m + 3.0)
    flight.avoiding, flight.events, flight.world = plan.avoiding, plan.events, world
    return flight


def flight_is_valid(world: World, flight: Flight, config: SynthConfig) -> str | None:
    """None when the flight is usable, else why not."""
    c = flight.centers
    if not np.isfinite(c).all():
        return "not finite"
    if np.abs(c[:, :2]).max() > world.scene.size_m / 2 - 10:
        return "leaves the scene"
    steps = np.linalg.norm(np.diff(c, axis=0), axis=1)
    if steps.mean() <= 1e-6 or steps.max() > config.max_speed_ratio * steps.mean():
        return "speed ratio"
    up_down = np.array([[0, 0, 1.0], [0, 0, -1.0], [1.0, 0, 0], [-1.0, 0, 0]])
    if not free_along(world, c[0], up_down, np.zeros(4)):
        return "starts inside an object"
    collider = world.collider
    if collider.sphere_hits(c[0], config.clearance_m):
        return "start not clear"
    for a, b in zip(c[:-1], c[1:]):
        if collider.segment_hits(a, b, config.clearance_m):
            return "collides"
    return None


def draw_flight(world: World, rng: np.random.Generator, config: SynthConfig, preferred: str,
                obstacle_rng: np.random.Generator | None = None, obstacle: ObstacleConfig | None = None) -> Flight:
    """A valid flight, preferably of type ``preferred`` (others when it cannot fit here);
    with ``obstacle_rng``, each try places a new block (``obstacle``, default
    ``config.obstacle``) ahead of its start (``sim.starts.place_obstacle``) and the flight
    must get past it."""
    obstacle = obstacle or config.obstacle
    order = [preferred] + [k for k in config.types if k != preferred]
    for kind in order:
        for _ in range(config.tries):
            flown, placed, pose = world, None, None
            if obstacle_rng is not None:
                center, quat, _ = sample_start(world, rng, config.start)
                flown, placed = place_obstacle(world, center, quat, obstacle_rng, obstacle)
                pose = (center, quat)
            flight = plan_flight(kind, flown, rng, config.seconds, config.start, config.planner, start_pose=pose)
            if flight_is_valid(flown, flight, config) is None:
                flight.obstacle = placed
                return flight
    raise RuntimeError(f"no valid flight in {world.scene.kind}-{world.scene.seed}"
                       + (" with a block ahead" if obstacle_rng is not None else ""))


# ---------------------------------------------------------------- writing

def normalise(centers: np.ndarray, quats: np.ndarray):
    """The final manifest's sample of a flight (``dataset.sample``): relative poses scaled
    to mean speed 1 per frame, local motions, and the scale."""
    scale = unit_scale(centers)
    return (*normalized_path(centers, quats, scale), scale)





def write_flight(world: World, flight: Flight, spec: dict, workdir: Path, config: SynthConfig) -> dict:
    """Render a flight's 3-fps images, write its frames table and TUM file into its own
    key folder (``media/synth/ab/<key>/``, renamed into place whole), return its row."""
    key = sha256_json(spec)
    media = workdir / "media"
    final = media / "synth" / key[:2] / key
    trajectory_id = key[:32]
    n = len(flight.centers)
    positions, rel_q, v, w, scale = normalise(flight.centers, flight.quats)
    camera = make_camera(config.resolution, flight.fpv)
    if not (final / "frames.parquet").is_file():
        image_frames = list(range(0, n, PER_IMAGE))
        stored, depth = {}, {}
        for i in image_frames:
            image, depth_m = world.renderer.render(to_matrix(flight.quats[i]), flight.centers[i], camera)
            stored[i] = store_jpeg(image, media, config.jpeg_quality)
            if config.depth:
                depth[i] = store_depth(depth_m, media)
        t = np.arange(n) / FPS
        frames = frame_table(trajectory_id, positions, rel_q, v, w, t, PER_IMAGE, stored,
                             depth=depth if config.depth else None)
        staging = media / "synth" / f".staging-{uuid.uuid4().hex[:8]}"
        staging.mkdir(parents=True)
        pq.write_table(frames, staging / "frames.parquet")
        write_tum(staging / "normalized.tum", t, positions, rel_q, "normalised: first frame at the origin, mean speed 1/frame")
        (staging / "flight.json").write_bytes(
            json.dumps(json_safe({"spec": spec, "params": flight.params,
                                                "centers_m": flight.centers, "quats": flight.quats})).encode())
        final.parent.mkdir(parents=True, exist_ok=True)
        try:
            staging.rename(final)
        except OSError:  # written meanwhile by another run: theirs is the same content
            shutil.rmtree(staging, ignore_errors=True)
    frames_sha = sha256_file(final / "frames.parquet")
    steps = np.linalg.norm(np.diff(flight.centers, axis=0), axis=1)
    row = {"item_key": key, "status": "ok", "trajectory_id": trajectory_id,
           "clip_id": f"synth/{spec['scene']}/{spec['index']}-{flight.kind}", "video_id": f"synth/{spec['scene']}",
           "start_time_s": 0.0, "trajectory_duration_s": n / FPS, "num_frames": n,
           "num_images": len(range(0, n, PER_IMAGE)), "scale": scale, "ukf_score": None,
           "max_speed_ratio": float(steps.max() / steps.mean()), "fpv": flight.fpv, "preset": f"synthetic:{flight.kind}",
           "registered_fraction": 1.0, "reproj_error": 0.0, "focal_px": float(camera.focal),
           "width": camera.width, "height": camera.height, "source": "synthetic",
           "frames_path": str(final / "frames.parquet"), "frames_sha256": frames_sha,
           "normalized_tum_path": str(final / "normalized.tum")}
    row["data_version"] = sha256_json({"stage": "synth", "payload": {k: v for k, v in row.items()
                                                                    if k not in ("frames_path", "normalized_tum_path")}})
    return row


def scene_plan(config: SynthConfig) -> list[tuple[SceneId, list[int]]]:
    """Which training scene flies which flight indices (deterministic from the seed)."""
    n_scenes = max(1, math.ceil(config.flights / config.flights_per_scene))
    offset = (config.seed * 7919) % (1_000_000 - n_scenes)
    ids = scene_ids("train", n_scenes, tuple(config.kinds), offset)
    return [(sid, list(range(i * config.flights_per_scene, min((i + 1) * config.flights_per_scene, config.flights))))
            for i, sid in enumerate(ids)]


def scene_flights(world: World, scene: SceneId, indices: list[int], config: SynthConfig):
    """(index, flight, spec) of every flight of one scene: each flight is a function of the
    seed, the scene and its index only, so ``synthesize`` and ``pipeline synth
    --via-pipeline`` fly the same paths for the same arguments."""
    for index in indices:
        rng = np.random.default_rng([config.seed, scene.seed, index, 0x5717])
        weights = np.array([TYPE_WEIGHTS.get(scene.kind, {}).get(t, 1.0) for t in config.types])
        preferred = config.types[int(rng.choice(len(config.types), p=weights / weights.sum()))]
        blocked = np.random.default_rng([config.seed, scene.seed, index, 0x0B57AC1E])
        ahead = config.obstacle_share > 0 and float(blocked.uniform()) < config.obstacle_share
        walled = ahead and config.wall_share > 0 and (
            float(np.random.default_rng([config.seed, scene.seed, index, 0x3A11]).uniform()) < config.wall_share)
        obstacle = config.wall if walled else config.obstacle
        flight = draw_flight(world, rng, config, preferred, blocked if ahead else None, obstacle)
        spec = {"synth": SYNTH_VERSION, "render": RENDER_VERSION, "scene": str(scene), "index": index,
                "seed": config.seed, "seconds": config.seconds, "resolution": config.resolution,
                "jpeg_quality": config.jpeg_quality, "clearance_m": config.clearance_m, "type": flight.kind,
                **({"depth": DEPTH_SIZE} if config.depth else {}),
                "scene_config": asdict(config.scene), "shading": asdict(config.shading),
                "start": asdict(config.start), "planner": asdict(config.planner),
                **({"obstacle": asdict(obstacle)} if ahead else {})}
        yield index, flight, json_safe(spec)


def flight_summary(world: World, flight: Flight, row: dict) -> dict:
    """What ``synth_report.json`` says of one flight: its manoeuvres, its smallest clearance
    (distance from every 15-fps centre to the scene mesh, python-fcl; between centres the
    validity check's 1-m capsule already holds) and metres per normalised unit."""
    steps = np.linalg.norm(np.diff(flight.centers, axis=0), axis=1)
    clearance = min(world.collider.distance(c) for c in flight.centers)
    target = 1.0 if flight.fpv else 0.5
    avoiding = flight.avoiding if flight.avoiding is not None else np.zeros(len(flight.centers), bool)
    return {"clip_id": row["clip_id"], "trajectory_id": row["trajectory_id"], "type": flight.kind, "fpv": flight.fpv,
            "avoided": bool(avoiding.any()), "avoiding_fraction": float(avoiding.mean()),
            "manoeuvres": flight.events, "min_clearance_m": float(clearance),
            "metres_per_unit": float(steps.mean()), "metres_per_unit_target": target,
            "unit_ratio": float(steps.mean() / target), "mean_speed_mps": float(steps.mean() * FPS),
            "start_height_m": flight.params.get("start_height"), "start_pitch_deg": flight.params.get("start_pitch_deg"),
            "obstacle_ahead": flight.obstacle,
            "open_side_turn": turned_to_open_side(flight.centers, flight.obstacle) if flight.obstacle else None}


def synth_scene(scene: SceneId, indices: list[int], config: SynthConfig, workdir: str) -> list[tuple[dict, dict]]:
    """Every flight of one scene (one joblib task): (manifest row, report entry) each."""
    world = load_world(scene, config.scene, config.shading, config.clearance_m)
    out = []
    for _, flight, spec in scene_flights(world, scene, indices, config):
        flown = flight.world or world  # with the block ahead of its start, if it has one
        row = write_flight(flown, flight, spec, Path(workdir), config)
        out.append((row, flight_summary(flown, flight, row)))
    return out


def synth_report(flights: list[dict]) -> dict:
    """The summary of ``synth_report.json``: the share of flights with an avoidance
    manoeuvre, the smallest clearance of any flight, and metres per unit against the
    simulator's (share within ±50 %), the manoeuvres by kind and by what they avoided
    (the material ahead: tree, building, metal = poles and wires, ground, …), overall and
    per flight type."""
    from collections import Counter

    def part(fs):
        if not fs:
            return {}
        ratio = np.array([f["unit_ratio"] for f in fs])
        blocked = [f for f in fs if f.get("obstacle_ahead")]
        walls = [f for f in blocked if "open_side" in f["obstacle_ahead"]]
        return {"flights": len(fs), "avoidance_share": float(np.mean([f["avoided"] for f in fs])),
                "obstacle_ahead_share": len(blocked) / len(fs),
                "wall_ahead_share": len(walls) / len(fs),
                "open_side_turn_share_of_walls": (float(np.mean([bool(f["open_side_turn"]) for f in walls]))
                                                  if walls else None),
                "avoidance_share_with_obstacle_ahead": (float(np.mean([f["avoided"] for f in blocked]))
                                                       if blocked else None),
                "min_clearance_m": float(min(f["min_clearance_m"] for f in fs)),
                "median_min_clearance_m": float(np.median([f["min_clearance_m"] for f in fs])),
                "unit_ratio_median": float(np.median(ratio)), "unit_ratio_range": [float(ratio.min()), float(ratio.max())],
                "unit_within_50pct_share": float(np.mean((ratio >= 0.5) & (ratio <= 1.5))),
                "manoeuvres": dict(Counter(e["kind"] for f in fs for e in f["manoeuvres"])),
                "manoeuvres_by_obstacle": dict(Counter(e.get("blocked_by", "?") for f in fs for e in f["manoeuvres"]))}
    types = sorted({f["type"] for f in flights})
    return {"summary": {**part(flights), "by_type": {t: part([f for f in flights if f["type"] == t]) for t in types}},
            "flights": flights}


# ---------------------------------------------------------------- videos (``--via-pipeline``)

def video_poses(flight: Flight, fps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(times, centres, camera→world quats) of the flight at a video frame rate: times k/fps
    over the 15-fps path's span, centres linearly and rotations by slerp between its poses
    (the paths are smooth at 15 fps; a 30-fps video then holds each planned pose exactly
    on its even frames)."""
    n = len(flight.centers)
    times = np.arange(int(np.floor((n - 1) / FPS * fps + 1e-9)) + 1) / fps
    centers, quats = interpolate(np.arange(n) / FPS, flight.centers, flight.quats, times)
    return times, centers, quats


def render_flight_video(world: World, flight: Flight, path: Path, resolution: str, fps: int,
                        crf: int = 20) -> dict:
    """Render the flight as an H.264 mp4 (written whole, then renamed to ``path``) and
    return its ground truth in ``sim.video.render_video``'s form: every video frame's
    world→camera pose (COLMAP convention) and camera centre, so
    ``sim.video.accuracy_against`` scores an sfm trajectory of it."""
    from fractions import Fraction

    import av

    camera = make_camera(resolution, flight.fpv)
    if camera.width % 2 or camera.height % 2:
        raise ValueError(f"video size {resolution}: H.264 (yuv420p) needs an even width and height")
    times, centers, quats = video_poses(flight, fps)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.{uuid.uuid4().hex[:8]}.tmp.mp4")
    frames = []
    with av.open(str(tmp), "w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=Fraction(int(fps), 1))
        stream.width, stream.height, stream.pix_fmt = camera.width, camera.height, "yuv420p"
        # the demo videos' encoder settings (sim/video.py): a keyframe every 2 s, no B-frames
        stream.options = {"crf": str(crf), "preset": "veryfast",
                          "x264-params": f"keyint={2 * fps}:min-keyint={fps}:bframes=0"}
        for index, (t, center, quat) in enumerate(zip(times, centers, quats)):
            R_cw = to_matrix(quat)
            image, _ = world.renderer.render(R_cw, center, camera)
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
            frame.pts = index
            for packet in stream.encode(frame):
                container.mux(packet)
            R = R_cw.T  # world→camera, COLMAP convention
            frames.append({"frame": index, "t": float(t), "qvec": from_matrix(R).round(9).tolist(),
                           "tvec": (-R @ center).round(6).tolist(), "center": center.round(6).tolist()})
        for packet in stream.encode():
            container.mux(packet)
    tmp.replace(path)
    return {"fps": int(fps), "width": camera.width, "height": camera.height, "fpv": flight.fpv,
            "K": camera.K().round(6).tolist(), "cuts_frames": [], "cuts_seconds": [],
            "convention": "world->camera (COLMAP): x_cam = R(qvec) x_world + tvec; qvec = (w,x,y,z)",
            "frames": frames}


def video_name(spec: dict, kind: str) -> str:
    """File stem (= the scrape stage's title) of a flight's video: scene, index, type and
    the spec's hash. An FPV flight says "fpv" in it, as an FPV upload's title would (the
    normalize stage reads the flag from the title)."""
    return f"{spec['scene']}-{spec['index']:05d}-{kind.replace('_', '-')}-{sha256_json(spec)[:10]}"


def video_scene(scene: SceneId, indices: list[int], config: SynthConfig, workdir: str) -> list[dict]:
    """Render every flight of one scene as an mp4 under ``W/videos/`` with its ground truth
    under ``W/synth_truth/`` (one joblib task). A video whose truth file exists is reused."""
    world = load_world(scene, config.scene, config.shading, config.clearance_m)
    videos, truths = Path(workdir) / "videos", Path(workdir) / "synth_truth"
    out = []
    for index, flight, spec in scene_flights(world, scene, indices, config):
        spec = {**spec, "video_resolution": config.video_resolution, "video_fps": config.video_fps,
                "video_crf": config.video_crf}
        del spec["resolution"], spec["jpeg_quality"]  # the 3-fps images are normalize's here
        spec.pop("depth", None)
        name = video_name(spec, flight.kind)
        video, truth_path = videos / f"{name}.mp4", truths / f"{name}.json"
        if not (video.is_file() and truth_path.is_file()):
            started = time.perf_counter()
            truth = render_flight_video(flight.world or world, flight, video, config.video_resolution, config.video_fps,
                                        config.video_crf)
            truth.update({"name": name, "spec": spec, "type": flight.kind, "params": flight.params,
                          "video": video.name, "video_sha256": sha256_file(video),
                          "render_s": time.perf_counter() - started})
            truths.mkdir(parents=True, exist_ok=True)
            R_cw = to_matrix(np.array([f["qvec"] for f in truth["frames"]])).transpose(0, 2, 1)
            write_tum(truths / f"{name}.tum", [f["t"] for f in truth["frames"]],
                      np.array([f["center"] for f in truth["frames"]]), from_matrix(R_cw),
                      f"ground truth of {video.name}: camera→world, world metres, every video frame")
            atomic_write_bytes(truth_path, json.dumps(json_safe(truth)).encode(), durable=False)
        out.append({"name": name, "scene": spec["scene"], "index": index, "type": flight.kind, "fpv": flight.fpv,
                    "video_path": str(video.resolve()), "truth_path": str(truth_path.resolve())})
    return out


def _per_scene(fn, plan, config: SynthConfig, workdir: Path, ordered: bool):
    """``fn(scene_id, flight_indices, config, workdir)`` for each scene of the plan: in
    this process for one job, else in ``config.jobs`` joblib workers (results in plan
    order when ``ordered``, else as they finish)."""
    from joblib import Parallel, delayed

    if config.jobs == 1:
        return (fn(sid, idx, config, str(workdir)) for sid, idx in plan)
    return Parallel(n_jobs=config.jobs, return_as="generator" if ordered else "generator_unordered")(
        delayed(fn)(sid, idx, config, str(workdir)) for sid, idx in plan)


def render_flight_videos(workdir: str | Path, config: SynthConfig, progress: bool = True, log=print) -> list[dict]:
    """The same flights as ``synthesize`` draws for this config, rendered as mp4s
    (``W/videos/<name>.mp4``, ``W/synth_truth/<name>.json`` and ``.tum``); one record per flight."""
    from tqdm import tqdm

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    plan = scene_plan(config)
    started = time.perf_counter()
    results = _per_scene(video_scene, plan, config, workdir, ordered=True)
    flights = []
    with tqdm(total=config.flights, desc="videos", disable=not progress) as bar:
        for chunk in results:
            flights.extend(chunk)
            bar.update(len(chunk))
    log(f"synth: {len(flights)} flight videos ({config.video_resolution} at {config.video_fps} fps) over "
        f"{len(plan)} training scenes in {time.perf_counter() - started:.1f} s → {workdir / 'videos'}")
    return flights


def synthesize(workdir: str | Path, config: SynthConfig | None = None, progress: bool = True, log=print) -> Path:
    """Render the flights and export ``workdir/dataset``; returns the dataset path."""
    from tqdm import tqdm

    config = config or SynthConfig()
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    plan = scene_plan(config)
    started = time.perf_counter()
    results = _per_scene(synth_scene, plan, config, workdir, ordered=False)
    rows, flights = [], []
    with tqdm(total=config.flights, desc="flights", disable=not progress) as bar:
        for chunk in results:
            rows.extend(r for r, _ in chunk)
            flights.extend(f for _, f in chunk)
            bar.update(len(chunk))
    view = pa.Table.from_pylist(rows, schema=VIEW_SCHEMA)
    link = export_dataset(view, workdir, log=log,
                          images=image_info(PER_IMAGE, parse_resolution(config.resolution), config.jpeg_quality))
    flights.sort(key=lambda f: f["clip_id"])
    report = synth_report(flights)
    atomic_write_bytes(workdir / "synth_report.json", json.dumps(json_safe(report), indent=1).encode(), durable=False)
    s = report["summary"]
    kinds: dict[str, int] = {}
    for r in rows:
        kind = r["preset"].partition(":")[2]
        kinds[kind] = kinds.get(kind, 0) + 1
    counts = ", ".join(f"{k} {v}" for k, v in sorted(kinds.items()))
    log(f"synth: {len(rows)} flights ({counts}) over {len(plan)} training scenes "
        f"in {time.perf_counter() - started:.1f} s; {100 * s['avoidance_share']:.0f} % with an avoidance manoeuvre, "
        f"smallest clearance {s['min_clearance_m']:.2f} m, metres per unit {s['unit_ratio_median']:.2f}× the "
        f"simulator's (median) → {workdir / 'synth_report.json'}")
    return link
