"""Stress clips for SfM: drone shots that are hard to reconstruct, with exact true poses.

Each clip is rendered through the procedural scenes (``sim.scenes``) and the Embree
renderer (``sim.render``) along an analytic camera path, encoded as H.264 mp4, and
returned with the true camera→world pose of every video frame. They exist to measure
what SfM recovers on the motions real drone footage is full of (issue 12):

==============  ================================================================
kind            motion (scene; heights above the highest surface under the path)
==============  ================================================================
``pan30``       yawing 30°/s, drifting 3 m/s, 50 m up, pitched 30° down (river valley)
``pan60``       the same at 60°/s
``pan120``      the same at 120°/s
``orbit``       60 m around a point on the ground at 6 m/s, 40 m above it, looking at it
``hover``       holding position: ±0.2 m of jitter, 3°/s of yaw, 30 m up
``forward5``    straight ahead at 5 m/s, 30 m up, camera pitched 20° down
``forward10``   the same at 10 m/s
``forward20``   the same at 20 m/s
``fpv_roll``    FPV lens (112.6°), 12 m/s, 15 m over a forest, banked S-turns and one
                360° barrel roll in a second
``water``       8 m/s, 25 m over open sea (dark, low-contrast water only)
``snow``        8 m/s, 30 m over arctic ice and snow (bright, low contrast)
==============  ================================================================

Shaken kinds (a realistic high-frequency motion on top of a path):

- ``gimbal_jitter``: 8 m/s ahead, 30 m up, the camera shaking 0.5–2° at 2–8 Hz on each
  axis (a loose or badly tuned gimbal);
- ``wind_sway``: drifting 3 m/s and yawing 5°/s, 40 m up, gusts swaying the drone
  ±0.5 m at 0.4–1.5 Hz and tilting the camera ±1° at 0.5–3 Hz (a gimbal lagging the wind);
- ``fpv_vibration``: FPV lens, 12 m/s over a forest, 20 m up, no gimbal: ±0.8° of
  propeller vibration at 8–14 Hz (aliased at 15 fps) on ±1.5° at 2–4 Hz.

These carry high-frequency motion: between keyframes half a second apart it
is invisible to interpolation, so only a pose measured at every 15-fps frame holds it
(issue 21). Their shake is drawn after the rest of the path, so the other kinds fly the
same poses as before it existed.

The path does not depend on the size (the same kind, seed, length and frame rate fly the
same poses at any resolution). Through the whole pipeline the FPV roll's barrel roll reads
as a cut to shot-split, so that clip becomes two.

Translation is barely observable in pans and hovers (the camera turns about a point that
hardly moves); forward flights and orbits see large parallax. ``quality.observability``
measures that from a reconstruction; ``bench/observability.py`` calibrates it on these.

Conventions (the project's, SPEC §1): world z up, metres; camera axes OpenCV's (x right,
y down, z forward); poses camera→world, quaternions (w, x, y, z). Video frame ``i`` is
shown at ``t = i / fps`` (pts ``i``, time base ``1/fps``). The same ``(kind, seconds,
fps, size, seed)`` gives the same poses on every run and the same pixels up to rare ray
ties (one CI run encoded two renders to different bytes; tests/test_observability.py
bounds the difference): the scene seed is ``seed`` and the path's random draws come
from ``numpy.random.default_rng([kind index, seed])``; x264 runs on one thread (its
output then depends only on its input).

Files (``out_dir``): ``<name>.mp4`` and ``<name>.json`` (the truth: poses, intrinsics,
the motion and scene), ``name = "<kind>-seed<seed>-<W>x<H>-<fps>fps-<seconds>s"``. A clip
whose files already exist with the same spec and ``STRESS_VERSION`` is loaded, not
rendered again (``reuse=False`` forces a render).
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import asdict, dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

from poses import FPS
from poses.io import trajectory_schema, write_tum
from poses.quaternion import colmap_from_camera, from_matrix, sign_continuous
from sim.paths import look_rotation
from sim.render import RENDER_VERSION, SceneRenderer, hfov_deg
from sim.scenes import WATER, SceneConfig, make_scene
from sim.world import Camera

STRESS_VERSION = "1"
"""Bump when a clip's path or pixels change for the same spec (cached clips re-render)."""


@dataclass(frozen=True)
class StressMotion:
    """How the camera moves in one kind of stress clip."""

    motion: str
    """``pan``, ``orbit``, ``hover``, ``forward`` or ``fpv_roll``."""
    scene: str
    """``sim.scenes`` kind flown over."""
    speed_mps: float = 0.0
    """Drift speed (pan), ground speed (forward, orbit, fpv_roll)."""
    yaw_rate_dps: float = 0.0
    """Yaw rate (pan, hover), degrees per second."""
    height_m: float = 50.0
    """Height above the highest surface (ground, tree top, water) under the path."""
    pitch_deg: float = -30.0
    """Camera pitch (negative: looking down); orbits look at their centre instead."""
    radius_m: float = 0.0
    """Orbit radius."""
    jitter_m: float = 0.0
    """Hover: amplitude of the position wobble on each axis."""
    surface: str = "any"
    """``water``: the path is over water and nearly every sampled view ray ends on water
    (``WATER_VIEW_FRACTION``; sky is left out); ``land``: no sampled view ray does."""
    fpv: bool = False
    """The FPV lens (12 mm on 36 mm: 112.6° horizontal) instead of the 24-mm one (73.7°)."""
    shake: tuple = ()
    """Camera shake on top of the path: ``(degrees, low Hz, high Hz)`` terms, each a sum of
    sines on every camera axis with about that peak amplitude and frequencies drawn in
    the band (``_shake``)."""
    sway_m: float = 0.0
    """Wind sway: position amplitude on each axis (metres), at ``sway_hz``."""
    sway_hz: tuple = (0.4, 1.5)


STRESS = {
    "pan30": StressMotion("pan", "river", speed_mps=3.0, yaw_rate_dps=30.0, height_m=50.0, pitch_deg=-30.0),
    "pan60": StressMotion("pan", "river", speed_mps=3.0, yaw_rate_dps=60.0, height_m=50.0, pitch_deg=-30.0),
    "pan120": StressMotion("pan", "river", speed_mps=3.0, yaw_rate_dps=120.0, height_m=50.0, pitch_deg=-30.0),
    "orbit": StressMotion("orbit", "river", speed_mps=6.0, radius_m=60.0, height_m=40.0),
    "hover": StressMotion("hover", "river", yaw_rate_dps=3.0, height_m=30.0, pitch_deg=-25.0, jitter_m=0.2),
    "forward5": StressMotion("forward", "river", speed_mps=5.0, height_m=30.0, pitch_deg=-20.0),
    "forward10": StressMotion("forward", "river", speed_mps=10.0, height_m=30.0, pitch_deg=-20.0),
    "forward20": StressMotion("forward", "river", speed_mps=20.0, height_m=30.0, pitch_deg=-20.0),
    "fpv_roll": StressMotion("fpv_roll", "forest", speed_mps=12.0, height_m=15.0, pitch_deg=-30.0, fpv=True),
    "water": StressMotion("forward", "coast", speed_mps=8.0, height_m=25.0, pitch_deg=-35.0, surface="water"),
    "snow": StressMotion("forward", "arctic", speed_mps=8.0, height_m=30.0, pitch_deg=-30.0, surface="land"),
    "gimbal_jitter": StressMotion("forward", "river", speed_mps=8.0, height_m=30.0, pitch_deg=-25.0,
                                  shake=((1.25, 2.0, 8.0),)),
    "wind_sway": StressMotion("pan", "river", speed_mps=3.0, yaw_rate_dps=5.0, height_m=40.0, pitch_deg=-30.0,
                              shake=((1.0, 0.5, 3.0),), sway_m=0.5),
    "fpv_vibration": StressMotion("forward", "forest", speed_mps=12.0, height_m=20.0, pitch_deg=-25.0, fpv=True,
                                  shake=((0.8, 8.0, 14.0), (1.5, 2.0, 4.0))),
}
STRESS_KINDS = tuple(STRESS)
"""Names of the stress clips ``render_stress_clip`` renders."""

SCENE_MARGIN_M = 110.0
"""The path stays this far inside the scene's edge, so most of every view sees the scene."""
PLACEMENT_TRIES = 400
WATER_VIEW_FRACTION = 0.95
"""``water`` clips: at least this share of the sampled view rays end on water (a rock
standing out of the sea may be in view, as at a real coast)."""


@dataclass
class TruePoses:
    """The true pose of every video frame."""

    t: np.ndarray
    """(N,) seconds: when frame i is shown (``i / fps``)."""
    centers: np.ndarray
    """(N, 3) camera centres, metres, world z up."""
    quats: np.ndarray
    """(N, 4) camera→world rotations (w, x, y, z), OpenCV camera axes, sign-continuous."""

    def __len__(self) -> int:
        return len(self.t)


@dataclass
class Intrinsics:
    """Pinhole camera of the clip (no distortion), in video pixels."""

    focal_px: float
    cx: float
    cy: float
    width: int
    height: int
    hfov_deg: float

    def K(self) -> np.ndarray:
        return np.array([[self.focal_px, 0, self.cx], [0, self.focal_px, self.cy], [0, 0, 1.0]])


@dataclass
class StressClip:
    """A rendered stress clip and its truth (what ``render_stress_clip`` returns)."""

    kind: str
    video: Path
    fps: int
    poses: TruePoses
    intrinsics: Intrinsics
    seed: int
    scene: str
    """The scene id flown over (``"river-0"``)."""
    motion: StressMotion

    @property
    def seconds(self) -> float:
        return len(self.poses) / self.fps

    def truth(self) -> dict:
        """The ground truth in ``sim.video.render_video``'s layout (world→camera ``qvec`` /
        ``tvec`` per video frame), so ``sim.video.accuracy_against(trajectory_path,
        clip.truth())`` measures an sfm row against it."""
        q_w2c, t_w2c = colmap_from_camera(self.poses.centers, self.poses.quats)
        frames = [{"frame": i, "t": float(self.poses.t[i]), "qvec": q_w2c[i].tolist(),
                   "tvec": t_w2c[i].tolist(), "center": self.poses.centers[i].tolist()}
                  for i in range(len(self.poses))]
        return {"name": self.video.stem, "fps": self.fps, "width": self.intrinsics.width,
                "height": self.intrinsics.height, "K": self.intrinsics.K().tolist(),
                "convention": "world->camera (COLMAP): x_cam = R(qvec) x_world + tvec; qvec = (w,x,y,z)",
                "frames": frames}


# ---------------------------------------------------------------- truth files

def write_truth_tum(clip: StressClip, path: str | Path) -> Path:
    """Every video frame's true pose as TUM text (``t x y z qx qy qz qw``, camera→world)."""
    write_tum(path, clip.poses.t, clip.poses.centers, clip.poses.quats,
              f"camera→world; true poses of stress clip {clip.video.stem}")
    return Path(path)


def write_truth_table(clip: StressClip, path: str | Path, fps: float = FPS) -> Path:
    """The truth as the sfm stage's trajectory table (``poses.io.trajectory_schema``): one
    row per ``1/fps`` tick, the video frame nearest it (as the stage samples), every row
    registered. ``poses.io.read_trajectory_table`` reads it; ukf-score can score it."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    ticks = np.arange(0.0, clip.seconds - 1e-6, 1.0 / fps)
    frames = np.minimum(np.rint(ticks * clip.fps).astype(int), len(clip.poses) - 1)
    centers, quats = clip.poses.centers[frames], clip.poses.quats[frames]
    q_w2c, t_w2c = colmap_from_camera(centers, quats)
    q_w2c = np.where(q_w2c[:, :1] < 0, -q_w2c, q_w2c)
    columns = {"frame": np.arange(len(ticks), dtype=np.int32), "t": clip.poses.t[frames],
               "video_frame": frames.astype(np.int64), "registered": np.ones(len(ticks), bool),
               "interpolated": np.zeros(len(ticks), bool),
               **{c: q_w2c[:, k] for k, c in enumerate(("qw", "qx", "qy", "qz"))},
               **{c: t_w2c[:, k] for k, c in enumerate(("tx", "ty", "tz"))},
               **{c: centers[:, k] for k, c in enumerate(("cx", "cy", "cz"))},
               "pose_source": ["truth"] * len(ticks)}
    pq.write_table(pa.Table.from_pydict(columns, schema=trajectory_schema()), path)
    return Path(path)


# ---------------------------------------------------------------- camera paths

def _camera(forward: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """Camera→world rotation looking along ``forward`` (horizon level), turned by ``roll``
    radians about the optical axis (positive: the image turns clockwise, right side down)."""
    R = look_rotation(np.asarray(forward, float))
    if roll:
        c, s = math.cos(roll), math.sin(roll)
        right, down = R[:, 0].copy(), R[:, 1].copy()
        R[:, 0], R[:, 1] = c * right + s * down, -s * right + c * down
    return R


def _direction(yaw: float, pitch: float) -> np.ndarray:
    return np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch)])


def _wobble(rng: np.random.Generator, t: np.ndarray, amplitude: float, freq=(0.1, 0.6)) -> np.ndarray:
    """A smooth random signal of about ``amplitude``: three sines (wind, a pilot's hand)."""
    out = np.zeros_like(t)
    for _ in range(3):
        out += amplitude / 3 * np.sin(2 * np.pi * rng.uniform(*freq) * t + rng.uniform(0, 2 * np.pi))
    return out


def _shake(rng: np.random.Generator, t: np.ndarray, terms) -> np.ndarray:
    """(N, 3, 3) small camera-frame rotations: per ``(degrees, low, high)`` term and camera
    axis, two sines of half that amplitude at frequencies drawn in [low, high] Hz."""
    from scipy.spatial.transform import Rotation

    rotvec = np.zeros((len(t), 3))
    for degrees, low, high in terms:
        for axis in range(3):
            for _ in range(2):
                rotvec[:, axis] += (math.radians(degrees) / 2
                                    * np.sin(2 * np.pi * rng.uniform(low, high) * t + rng.uniform(0, 2 * np.pi)))
    return Rotation.from_rotvec(rotvec).as_matrix()


def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _plan(m: StressMotion, t: np.ndarray, rng: np.random.Generator, half: float):
    """One draw of a path: horizontal positions (N, 2), height offsets (N,), a function of
    the clip's altitude giving the rotations (N, 3, 3), and the point the path is anchored
    at (its middle; an orbit's centre)."""
    n = len(t)
    seconds = float(t[-1]) if n else 0.0
    dt = float(t[1] - t[0]) if n > 1 else 1.0
    mid = rng.uniform(-half, half, 2)
    yaw0 = rng.uniform(0, 2 * np.pi)
    pitch = math.radians(m.pitch_deg)
    flat = np.zeros(n)
    if m.motion == "pan":
        drift = rng.uniform(0, 2 * np.pi)
        sign = float(rng.choice([-1.0, 1.0]))
        xy = mid + m.speed_mps * (t - seconds / 2)[:, None] * np.array([math.cos(drift), math.sin(drift)])
        yaw = yaw0 + sign * math.radians(m.yaw_rate_dps) * t
        return xy, flat, (lambda z: np.array([_camera(_direction(a, pitch)) for a in yaw])), mid
    if m.motion == "hover":
        xy = mid + np.stack([_wobble(rng, t, m.jitter_m), _wobble(rng, t, m.jitter_m)], 1)
        dz = _wobble(rng, t, m.jitter_m)
        yaw = yaw0 + math.radians(m.yaw_rate_dps) * t + _wobble(rng, t, math.radians(0.3))
        tilt = pitch + _wobble(rng, t, math.radians(0.3))
        return xy, dz, (lambda z: np.array([_camera(_direction(a, b)) for a, b in zip(yaw, tilt)])), mid
    if m.motion == "orbit":
        sign = float(rng.choice([-1.0, 1.0]))
        angle = yaw0 + sign * m.speed_mps / m.radius_m * t
        xy = mid + m.radius_m * np.stack([np.cos(angle), np.sin(angle)], 1)

        def look_at_centre(altitude):
            target, heights = altitude  # the centre's height, the camera's per frame
            aim = np.array([*mid, target])
            return np.array([_camera(aim - np.array([x, y, h])) for (x, y), h in zip(xy, heights)])
        return xy, flat, look_at_centre, mid
    if m.motion in ("forward", "fpv_roll"):
        heading0 = (math.atan2(-mid[1], -mid[0]) + rng.uniform(-0.6, 0.6) if m.surface == "any"
                    else yaw0)  # towards the scene's middle, unless it must stay over one surface
        if m.motion == "forward":
            heading = heading0 + _wobble(rng, t, 0.05, (0.05, 0.2))
        else:  # banked S-turns
            turn_rate = math.radians(35) * np.sin(2 * np.pi * rng.uniform(0.15, 0.3) * t + rng.uniform(0, 2 * np.pi))
            heading = heading0 + np.cumsum(turn_rate) * dt
        step = np.r_[0.0, np.full(n - 1, dt * m.speed_mps)]
        xy = np.cumsum(step[:, None] * np.stack([np.cos(heading), np.sin(heading)], 1), 0)
        xy = xy - xy[n // 2] + mid
        if m.motion == "forward":
            return xy, flat, (lambda z: np.array([_camera(_direction(a, pitch)) for a in heading])), mid
        bank = np.clip(turn_rate * m.speed_mps / 9.81, -0.7, 0.7)  # coordinated turn: tan(bank) = v ω / g
        start = rng.uniform(0.3, 0.5) * seconds  # one barrel roll: 360° in a second
        roll = bank + 2 * np.pi * _smoothstep((t - start) / 1.0)
        return xy, flat, (lambda z: np.array([_camera(_direction(a, pitch), r) for a, r in zip(heading, roll)])), mid
    raise ValueError(f"unknown stress motion {m.motion!r}")


class _Placement(Exception):
    pass


def _surface(renderer: SceneRenderer, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Height of the highest surface below each point (ground, water, tree top) and
    whether it is water."""
    top = float(renderer.scene.vertices[:, 2].max()) + 10
    origins = np.c_[xy, np.full(len(xy), top)].astype(np.float32)
    hits = renderer.cast(origins, np.broadcast_to(np.array([0, 0, -1.0], np.float32), origins.shape))
    if not hits.hit.all():
        raise _Placement("off the scene")
    return top - hits.t, renderer.scene.materials[hits.prim] == WATER


def _view_surfaces(renderer: SceneRenderer, camera: Camera, centers, R_cw) -> np.ndarray:
    """Water or not, for the rays through a 3×3 grid of image points, in every 10th frame
    (rays that hit nothing — sky — are left out)."""
    u = np.array([0.1, 0.5, 0.9]) * camera.width
    v = np.array([0.1, 0.5, 0.9]) * camera.height
    uu, vv = np.meshgrid(u, v)
    rays = np.c_[(uu.ravel() - camera.width / 2) / camera.focal, (vv.ravel() - camera.height / 2) / camera.focal,
                 np.ones(9)]
    water = []
    for k in range(0, len(centers), 10):
        hits = renderer.cast(np.broadcast_to(centers[k].astype(np.float32), (9, 3)), (rays @ R_cw[k].T).astype(np.float32))
        water += list(renderer.scene.materials[hits.prim[hits.hit]] == WATER)
    return np.array(water, bool)


def plan_stress_path(kind: str, renderer: SceneRenderer, camera: Camera, n: int, fps: float, seed: int):
    """Centres (N, 3) and camera→world rotations (N, 3, 3) of a stress clip: drawn until the
    path keeps its height above everything under it, stays inside the scene and sees the
    surface its kind asks for."""
    m = STRESS[kind]
    rng = np.random.default_rng([STRESS_KINDS.index(kind), seed])
    t = np.arange(n) / fps
    half = renderer.scene.size_m / 2 - SCENE_MARGIN_M
    # fast flights are centred near the middle (they cross more of the scene)
    fast = m.motion in ("forward", "fpv_roll") and m.surface == "any"
    for _ in range(PLACEMENT_TRIES):
        xy, dz, rotations, anchor = _plan(m, t, rng, 0.5 * half if fast else half)
        # shake and sway are drawn after the path (kinds without them draw nothing more)
        shake = _shake(rng, t, m.shake) if m.shake else None
        if m.sway_m:
            xy = xy + np.stack([_wobble(rng, t, m.sway_m, m.sway_hz) for _ in range(2)], 1)
            dz = dz + _wobble(rng, t, m.sway_m, m.sway_hz)
        try:
            if np.abs(xy).max() > renderer.scene.size_m / 2 - SCENE_MARGIN_M:
                raise _Placement("leaves the scene")
            below, wet = _surface(renderer, xy)
            if m.surface == "water" and not wet.all():
                raise _Placement("not over water")
            # one altitude for the whole clip: a drone holds its height, above the highest
            # thing it passes over
            z = float(below.max()) + m.height_m + dz
            if m.motion == "orbit":  # the height is above the centre it looks at
                target = float(_surface(renderer, anchor[None])[0][0]) + 2.0
                z = np.full(n, max(float(below.max()) + 10.0, target + m.height_m))
                R = rotations((target, z))
            else:
                R = rotations(z)
            if shake is not None:  # camera→world, turned about the camera's own axes
                R = R @ shake
            centers = np.c_[xy, z]
            if m.surface in ("water", "land"):
                seen_water = _view_surfaces(renderer, camera, centers, R)
                if m.surface == "water" and seen_water.mean() < WATER_VIEW_FRACTION:
                    raise _Placement("sees land")
                if m.surface == "land" and seen_water.any():
                    raise _Placement("sees water")
            return centers, R
        except _Placement:
            continue
    raise RuntimeError(f"stress clip {kind!r} (seed {seed}): no placement in {renderer.scene.kind}-{seed} "
                       f"after {PLACEMENT_TRIES} tries")


# ---------------------------------------------------------------- rendering

def clip_name(kind: str, seconds: float, fps: int, size: tuple[int, int], seed: int) -> str:
    h, w = size
    return f"{kind}-seed{seed}-{w}x{h}-{fps}fps-{seconds:g}s"


def _spec(kind, seconds, fps, size, seed) -> dict:
    return {"kind": kind, "seconds": float(seconds), "fps": int(fps), "size": [int(size[0]), int(size[1])],
            "seed": int(seed), "stress_version": STRESS_VERSION, "render_version": RENDER_VERSION,
            "motion": json.loads(json.dumps(asdict(STRESS[kind])))}  # tuples as the file has them


def render_stress_clip(kind: str, out_dir: str | Path, *, seconds: float = 5.0, fps: int = 30,
                       size: tuple[int, int] = (720, 1280), seed: int = 0, reuse: bool = True) -> StressClip:
    """Render (or, with ``reuse``, load an identical earlier render of) one stress clip.

    ``size`` is (height, width). Returns the clip with its true poses; the files are
    ``out_dir/<name>.mp4`` and ``out_dir/<name>.json`` (see the module docstring)."""
    import av

    if kind not in STRESS:
        raise ValueError(f"unknown stress clip kind {kind!r}; one of {', '.join(STRESS_KINDS)}")
    if seconds <= 0 or int(fps) != fps or fps <= 0:
        raise ValueError(f"stress clip {kind!r}: seconds must be > 0 and fps a positive integer "
                         f"(got {seconds}, {fps})")
    h, w = int(size[0]), int(size[1])
    if h < 16 or w < 16 or h % 2 or w % 2:
        raise ValueError(f"stress clip {kind!r}: size (height, width) must be even and ≥ 16, got {size}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    name = clip_name(kind, seconds, fps, (h, w), seed)
    video, truth_path = out_dir / f"{name}.mp4", out_dir / f"{name}.json"
    spec = _spec(kind, seconds, fps, (h, w), seed)
    if reuse and video.is_file() and truth_path.is_file():
        stored = json.loads(truth_path.read_text())
        if stored.get("spec") == spec:
            return load_stress_clip(truth_path)

    m = STRESS[kind]
    scene = make_scene(m.scene, seed, SceneConfig(skirt=False))  # the renders the thresholds were calibrated on
    camera = Camera(width=w, height=h, hfov_deg=hfov_deg(m.fpv))
    renderer = SceneRenderer(scene, camera)
    n = int(round(seconds * fps))
    centers, R_cw = plan_stress_path(kind, renderer, camera, n, fps, seed)
    quats = sign_continuous(from_matrix(R_cw))
    tmp = out_dir / f".{name}.{os.getpid()}.mp4.tmp"
    with av.open(str(tmp), "w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=Fraction(int(fps), 1))
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        # one x264 thread: the bitstream then depends only on the frames
        stream.options = {"crf": "18", "preset": "veryfast", "threads": "1",
                          "x264-params": f"keyint={2 * int(fps)}:min-keyint={int(fps)}:bframes=0"}
        for i in range(n):
            image, _ = renderer.render(R_cw[i], centers[i])
            frame = av.VideoFrame.from_ndarray(image, format="rgb24")
            frame.pts = i
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    os.replace(tmp, video)
    intrinsics = Intrinsics(float(camera.focal), w / 2, h / 2, w, h, float(camera.hfov_deg))
    truth = {"spec": spec, "video": video.name, "scene": str(scene.id), "intrinsics": asdict(intrinsics),
             "convention": "camera->world, world z up (metres), OpenCV camera axes, quaternions (w, x, y, z); "
                           "frame i shown at t = i / fps",
             "t": (np.arange(n) / fps).tolist(), "centers": centers.tolist(), "quats": quats.tolist()}
    tmp_json = truth_path.with_name(f".{truth_path.name}.{os.getpid()}.tmp")
    tmp_json.write_text(json.dumps(truth))
    os.replace(tmp_json, truth_path)
    return load_stress_clip(truth_path)


def load_stress_clip(truth_path: str | Path) -> StressClip:
    """A clip rendered earlier, from its ``.json`` (the ``.mp4`` beside it)."""
    truth_path = Path(truth_path)
    try:
        truth = json.loads(truth_path.read_text())
        spec = truth["spec"]
        poses = TruePoses(np.asarray(truth["t"], float), np.asarray(truth["centers"], float),
                          np.asarray(truth["quats"], float))
        intrinsics = Intrinsics(**truth["intrinsics"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{truth_path}: not a stress clip's truth file ({type(exc).__name__}: {exc})") from None
    video = truth_path.with_name(truth["video"])
    if not video.is_file():
        raise FileNotFoundError(f"{truth_path}: its video {video.name} is missing")
    return StressClip(kind=spec["kind"], video=video, fps=spec["fps"], poses=poses, intrinsics=intrinsics,
                      seed=spec["seed"], scene=truth["scene"], motion=StressMotion(**spec["motion"]))
