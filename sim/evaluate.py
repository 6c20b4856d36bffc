"""Closed-loop evaluation: fly policies from the same starts, measure, report.

    from sim.evaluate import EvalConfig, evaluate
    report = evaluate(["straight", "orbit"], EvalConfig(scenes=11, starts=3), "runs/eval")

Every policy flies exactly the same episodes: evaluation scene i is
``sim.scenes.scene_ids("eval", N)[i]`` and start k on it is drawn by
``sim.env.start_rng(scene, k)``; one task flies every policy from one start, so a
paired comparison is exact. Tasks run in parallel with joblib (processes: embreex holds
the GIL) or on a Dask cluster (``executor="dask"``, ``dask_run_starts``); each worker keeps
the last two scenes it built.

Metrics per episode (docs/SIMULATOR.md states them with the paper's Table 2):

- ``collided``: the swept sphere touched the scene; ``collision rate`` is their mean;
- ``flight_time_s``: seconds flown before the first contact (the episode length if none);
- ``distance_m``: length of the flown path;
- ``dv`` and ``dw``: the maximum relative change of velocity and angular velocity between
  consecutive 15-fps steps (``smoothness``);
- ``passed`` (start sets with a block only): no contact and the last position beyond the
  block's far face (``sim.starts.passed_block``): circling in the open is not passing;
- ``open_side_turn`` (``wall-ahead`` only): it ended ≥ 1 m to the side where the wall is
  open (``sim.starts.turned_to_open_side``): ≈ 50 % for anything blind.

Policies come from a registry of factories, ``name[:arg]`` → Policy: ``straight``,
``straight:1.5``, ``orbit``, ``orbit:25``, ``constant[:stats.json]``; learned policies
register themselves by name (``register_policy("dvgformer", factory, motion_mean=…)``, the
factory taking the text after the colon, e.g. a checkpoint path) from ``app/``, which may
import ``train/``. ``LABEL=name[:arg]`` names a policy's row in the report, plots and
videos (default: the checkpoint's run folder, ``runs/dvg/checkpoint.pt`` → ``dvg``); no
report holds an absolute path.

Every report has a ``constant`` row (``EvalConfig.constant``): the training set's mean
motion, flown blind — from the first learned policy's checkpoint statistics, or from
``EvalConfig.constant_stats`` (a dataset's ``stats.json``), else
``sim.heuristics.SYNTH_MEAN_MOTION``. Start sets (``sim.starts``): ``training`` (the
training flights' start distribution), ``obstacle-ahead`` (the same starts with a block
10–40 m ahead) and ``wall-ahead`` (a tall wall with one open end, left or right). Every
pair of policies gets paired differences (same starts) with
bootstrap intervals.
"""
from __future__ import annotations

import json
import math
import os
import re
import time
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from poses import FPS
from pipeline.threads import policy_threads, set_threads, thread_budget
from poses.path import motions
from sim.env import DroneEnv, EnvConfig, StartConfig, json_safe, load_world
from sim.heuristics import SYNTH_MEAN_MOTION, ConstantPolicy, OrbitPolicy, StraightPolicy, mean_motion_of
from sim.policy import Policy
from sim.render import ShadingConfig
from sim.scenes import SCENE_TYPES, SceneConfig, SceneId, scene_ids
from sim.starts import START_SETS, episode_start, passed_block, turned_to_open_side

# ---------------------------------------------------------------- policy registry

PolicyFactory = Callable[[str | None], Policy]
POLICIES: dict[str, PolicyFactory] = {}
"""name → factory(arg or None) → Policy. Factories must be importable module-level
functions: joblib sends them to worker processes by reference."""
MOTION_MEANS: dict[str, Callable[[str], tuple]] = {}
"""name → reader(arg) → the six mean motions of the data the policy was trained on (a
learned policy's checkpoint statistics): what the report's ``constant`` row flies."""


def register_policy(name: str, factory: PolicyFactory, motion_mean: Callable[[str], tuple] | None = None) -> None:
    if ":" in name or "=" in name:
        raise ValueError("a policy name has no ':' or '=' (LABEL=name:arg)")
    POLICIES[name] = factory
    if motion_mean is not None:
        MOTION_MEANS[name] = motion_mean


def positive_number(arg: str, what: str, limit: float) -> float:
    """A policy argument that must be a finite number in (0, limit]."""
    try:
        value = float(arg)
    except ValueError:
        raise ValueError(f"{what} must be a number, got {arg!r}") from None
    if not (math.isfinite(value) and 0 < value <= limit):
        raise ValueError(f"{what} must be a finite number > 0 and ≤ {limit:g}, got {arg!r}")
    return value


def straight_factory(arg: str | None) -> Policy:
    """``straight[:SPEED]``: constant motion along the optical axis (units per step)."""
    return StraightPolicy(speed=positive_number(arg, "straight:SPEED", 100.0) if arg else 1.0)


def orbit_factory(arg: str | None) -> Policy:
    """``orbit[:RADIUS]``: circle a point RADIUS units ahead (default 40 units: 20 m non-FPV)."""
    return OrbitPolicy(radius=positive_number(arg, "orbit:RADIUS", 1e5) if arg else 40.0)


def constant_factory(arg: str | None) -> Policy:
    """``constant[:SOURCE]``: the mean motion of a dataset (SOURCE: its ``stats.json`` or
    folder, or six comma-separated numbers; default ``SYNTH_MEAN_MOTION``), every step."""
    return ConstantPolicy(mean_motion_of(arg) if arg else SYNTH_MEAN_MOTION)


register_policy("straight", straight_factory)
register_policy("orbit", orbit_factory)
register_policy("constant", constant_factory)
HEURISTIC_FACTORIES = (straight_factory, orbit_factory, constant_factory)
"""The built-in non-learned policies; every other factory counts as learned in the report
(``report["learned"]``, which the preference study pairs against by default)."""

_LABEL = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]*$")


def parse_policy(text: str) -> tuple[str, str]:
    """``LABEL=name[:arg]`` or ``name[:arg]`` → (label, spec). The default label is the
    spec, except that a checkpoint (an argument that is a path) is named by its run folder
    (``dvgformer:runs/dvg/checkpoint.pt`` → ``dvg``) and ``constant`` by its name."""
    head, eq, rest = text.partition("=")
    if eq and head and ":" not in head and "/" not in head:
        if not _LABEL.match(head):
            raise ValueError(f"policy label {head!r}: letters, digits and _ . + - only")
        return head, rest
    name, _, arg = text.partition(":")
    if name == "constant":
        return "constant", text
    if arg and _is_path(arg):
        # ``CKPT@ARG`` (dvgformer-foresight:runs/dvg/checkpoint@0.5): the folder is before the @
        p = Path(arg.rpartition("@")[0] if "@" in Path(arg).name else arg)
        folder = p.parent if (p.suffix or p.name.startswith("checkpoint")) else p
        label = folder.name or name
        return (label if _LABEL.match(label) else _safe(label)), text
    return text, text


def _is_path(arg: str) -> bool:
    return "/" in arg or os.sep in arg or arg.endswith((".pt", ".safetensors", ".json")) or Path(arg).exists()


def public_path(path: str) -> str:
    """A path as a report may show it: relative to the working directory when under it,
    else its last two parts (``…/dvg/checkpoint.pt``): never the machine's absolute path."""
    p = Path(path)
    if not p.is_absolute():
        return str(path)
    try:
        return str(p.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return "…/" + "/".join(p.parts[-2:])


_ABSOLUTE = re.compile(r"(?:(?<=^)|(?<=[\s:=,'\"]))/[^\s:=,'\"]+")


def public_text(text: str) -> str:
    """``text`` with every absolute path in it replaced by ``public_path``'s form."""
    return _ABSOLUTE.sub(lambda m: public_path(m.group(0)), text)


def resolve_policy(spec: str) -> tuple[PolicyFactory, str | None]:
    spec = parse_policy(spec)[1]
    name, _, arg = spec.partition(":")
    if name not in POLICIES:
        raise KeyError(f"unknown policy {name!r}; registered: {', '.join(sorted(POLICIES))}")
    return POLICIES[name], (arg or None)


def make_policy(spec: str) -> Policy:
    """The policy that ``spec`` (``name[:arg]``) names."""
    factory, arg = resolve_policy(spec)
    return factory(arg)


# ---------------------------------------------------------------- metrics

OMEGA_FLOOR_RAD_PER_STEP = math.radians(1.0) / FPS
"""Floor on the mean angular speed in Δω's denominator (1°/s): a path that barely turns
would otherwise turn numerical dust into huge relative changes."""


def smoothness(centers: np.ndarray, quats: np.ndarray) -> tuple[float, float]:
    """(Δv, Δω) of a 15-fps path, as fractions (×100 for %)::

        v_t, ω_t = poses.path.motions(C, q)          # local motion of step t (m, rad)
        Δv = max_t ‖v_{t+1} − v_t‖ / mean_t ‖v_t‖
        Δω = max_t ‖ω_{t+1} − ω_t‖ / max(mean_t ‖ω_t‖, 1°/s)

    Motions are in the current camera's frame (what a policy outputs), so a steady orbit
    or a steady pan has Δv = Δω = 0. NaN when the path has fewer than three poses."""
    if len(centers) < 3:
        return float("nan"), float("nan")
    v, w = motions(np.asarray(centers, float), np.asarray(quats, float))
    speed = np.linalg.norm(v, axis=1).mean()
    jump_v = np.linalg.norm(np.diff(v, axis=0), axis=1).max()
    jump_w = np.linalg.norm(np.diff(w, axis=0), axis=1).max()
    dv = 0.0 if jump_v == 0 else (jump_v / speed if speed > 0 else float("nan"))
    dw = 0.0 if jump_w == 0 else jump_w / max(np.linalg.norm(w, axis=1).mean(), OMEGA_FLOOR_RAD_PER_STEP)
    return float(dv), float(dw)


def bootstrap_ci(values, samples: int = 2000, seed: int = 0, level: float = 0.95) -> tuple[float, float, float]:
    """(mean, low, high): percentile bootstrap interval of the mean over episodes (NaN left out)."""
    x = np.asarray([v for v in values if v is not None and np.isfinite(v)], float)
    if not len(x):
        return float("nan"), float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, len(x), (samples, len(x)))].mean(1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return float(x.mean()), float(lo), float(hi)


# ---------------------------------------------------------------- configuration

@dataclass
class EvalConfig:
    """What an evaluation flies (the same for every policy)."""

    scenes: int = 11
    """Evaluation scenes, kinds in turn (11 = one of each natural type and a city)."""
    starts: int = 3
    """Starts per scene (the paper: 3 per natural scene, 10 per city)."""
    seconds: float = 10.0
    """Episode length (the paper: 10 s, and 20 s with chunking)."""
    kinds: tuple = SCENE_TYPES
    scene_offset: int = 0
    """Index of the first evaluation scene (to fly a different set of the eval split)."""
    fpv: bool = False
    resolution: str = "168x294"
    jobs: int = 2
    """Worker processes (joblib); 1 runs in this process."""
    batch: int = 1
    """Episodes a learned policy flies at once (``sim.vector``: one decoder call per token
    and one backbone call per frame for all of them); 1: one at a time."""
    plots: bool = True
    """A top-down + 3D plot per start (every policy's episode from it)."""
    video: bool = False
    """An mp4 per episode, every 15-fps pose re-rendered (≈ 3 s per 10-s episode)."""
    bootstrap: int = 2000
    """Bootstrap resamples for the confidence intervals."""
    backend: str = "embree"
    """RGB renderer of the observations: "embree" or "blender" (``sim.blender``)."""
    blender_samples: int = 1
    start_set: str = "training"
    """Named start set (``sim.starts.START_SETS``): ``training`` (the training flights'
    start distribution), ``obstacle-ahead`` (the same starts with a block 10–40 m ahead) or
    ``wall-ahead`` (a wall too tall to climb, open at one end: which way to turn must be seen)."""
    constant: bool = True
    """Add the ``constant`` row (the training set's mean motion, flown blind) when the
    policies do not name it."""
    constant_stats: str | None = None
    """A dataset's ``stats.json`` (or its folder) for ``constant``'s mean motion; None: the
    first learned policy's checkpoint statistics, else ``SYNTH_MEAN_MOTION``."""
    scene: SceneConfig = field(default_factory=SceneConfig)
    start: StartConfig = field(default_factory=StartConfig)
    shading: ShadingConfig = field(default_factory=ShadingConfig)

    def env_config(self) -> EnvConfig:
        return EnvConfig(split="eval", kinds=tuple(self.kinds), seconds=self.seconds, fpv=self.fpv,
                         resolution=self.resolution, backend=self.backend, blender_samples=self.blender_samples,
                         scene=self.scene, start=self.start, shading=self.shading)

    def episodes(self) -> list[tuple[SceneId, int]]:
        """(scene, start index) of every episode, scene-major."""
        ids = scene_ids("eval", self.scenes, tuple(self.kinds), self.scene_offset)
        return [(sid, k) for sid in ids for k in range(self.starts)]


# ---------------------------------------------------------------- episodes

def run_episode(env: DroneEnv, policy: Policy, scene, start: int, pose=None) -> dict:
    """Fly one episode from start #``start`` of ``scene`` (a SceneId, its name, or a Scene;
    ``pose`` overrides the start); returns its record (metrics, the world path under ``path``)."""
    started, cpu_started = time.perf_counter(), time.process_time()
    options = {"scene": scene, "start": start}
    if pose is not None:
        options["pose"] = pose
    obs, info = env.reset(options=options)
    policy.reset(obs, fpv=env.config.fpv)
    policy_s = 0.0
    terminated = truncated = False
    invalid_action = None
    while not (terminated or truncated):
        t = time.perf_counter()
        action = policy.select_action(obs)
        policy_s += time.perf_counter() - t
        if not np.isfinite(np.asarray(action, float)).all():
            # NaN poses never collide: flying on would count a broken policy as safe
            invalid_action = f"non-finite action at step {len(env.trajectory()[0]) - 1}"
            break
        obs, _, terminated, truncated, info = env.step(action)
    return episode_record(env, start, invalid_action, time.perf_counter() - started,
                          time.process_time() - cpu_started, policy_s)


def episode_record(env: DroneEnv, start: int, invalid_action: str | None, episode_s: float, episode_cpu_s: float,
                   policy_s: float) -> dict:
    """The record of the episode ``env`` has just flown (``run_episode``; the batched loop
    of ``sim.vector`` builds the same one)."""
    centers, quats = env.trajectory()
    collision = env.collision
    steps = len(centers) - 1
    lengths = np.linalg.norm(np.diff(centers, axis=0), axis=1)
    distance = float(lengths.sum())
    flown = float(steps)
    if collision is not None:  # the part of the colliding step flown before contact
        flown += collision["fraction"]
        distance += float(np.linalg.norm(np.asarray(collision["center"]) - centers[-1]))
    dv, dw = smoothness(centers, quats)
    return {"scene": str(env.scene_id), "kind": env.scene_id.kind, "start": start,
            # an episode ended by a non-finite action is a failure, counted with the collisions
            "collided": collision is not None or invalid_action is not None, "invalid_action": invalid_action,
            "collision_step": collision["step"] if collision else None,
            "flight_time_s": flown / FPS, "distance_m": distance, "dv": dv, "dw": dw,
            "steps": steps, "episode_s": episode_s, "episode_cpu_s": episode_cpu_s, "policy_s": policy_s,
            "start_center": centers[0].tolist(), "start_quat": quats[0].tolist(),
            "path": {"centers": centers, "quats": quats, "contact": collision["center"] if collision else None}}


_POLICY_CACHE: dict = {}


def _policy(label: str, factory: PolicyFactory, arg: str | None) -> Policy:
    """One instance per policy per worker process (a learned policy loads its checkpoint once)."""
    key = (label, factory, arg)
    if key not in _POLICY_CACHE:
        _POLICY_CACHE[key] = factory(arg)
    return _POLICY_CACHE[key]


def _safe(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in text)


def run_start(policies: list[tuple[str, PolicyFactory, str | None]], scene: SceneId, start: int,
              config: EvalConfig, out_dir: str | None) -> list[dict]:
    """Every policy (``(label, factory, arg)``) from one start (one joblib task), with its
    plot and videos. The start (and, for ``obstacle-ahead``, its obstacle) is built once
    and flown by every policy."""
    env = DroneEnv(config.env_config())
    t = time.perf_counter()  # the scene once per worker (cached): reported apart from the episodes
    world = load_world(scene, env.config.scene, env.config.shading, env.config.radius_m)
    world, pose, placed = episode_start(world, scene, start, env.config.fpv, config.start_set, env.config.start)
    scene_load_s = time.perf_counter() - t
    set_threads(policy_threads(thread_budget(config.jobs)))  # policy work on one thread (pipeline.threads)
    records = []
    for label, factory, arg in policies:
        record = run_episode(env, _policy(label, factory, arg), world, start, pose=pose)
        records.append(finish_record(record, label, env, scene, start, config, out_dir, scene_load_s, placed))
    env.close()
    return finish_start(env.world, records, scene, start, config, out_dir)


def finish_record(record: dict, label: str, env: DroneEnv, scene, start: int, config: EvalConfig,
                  out_dir: str | None, scene_load_s: float, placed: dict | None) -> dict:
    """An episode's record with its policy label, start set and video (``run_start``, and
    the batched ``sim.vector.run_starts_batched``)."""
    record["policy"] = label
    record["scene_load_s"] = scene_load_s
    record["start_set"] = config.start_set
    if placed:
        record.update(placed)
        record["passed"] = passed_block(record["path"]["centers"], record["collided"], placed["obstacle"])
        record["open_side_turn"] = turned_to_open_side(record["path"]["centers"], placed["obstacle"])
    if out_dir and config.video:
        path = Path(out_dir) / "episodes" / str(scene) / f"start{start}-{_safe(label)}.mp4"
        write_video(env, record["path"], path)
        record["video"] = str(path.relative_to(out_dir))
    return record


def finish_start(world, records: list[dict], scene, start: int, config: EvalConfig, out_dir: str | None) -> list[dict]:
    """One start's records with their plot, paths rounded for the report."""
    if out_dir and config.plots:
        path = Path(out_dir) / "episodes" / str(scene) / f"start{start}.png"
        plot_start(world, records, path, title=f"{scene} start {start}")
        for r in records:
            r["plot"] = str(path.relative_to(out_dir))
    for r in records:
        r["path"] = {k: (np.asarray(v).round(4).tolist() if v is not None else None) for k, v in r["path"].items()}
    return records


def write_video(env: DroneEnv, path_record: dict, path: Path, fps: int = FPS) -> None:
    """An H.264 mp4 of an episode: every 15-fps pose rendered again."""
    from fractions import Fraction

    import av

    from poses.quaternion import to_matrix

    path.parent.mkdir(parents=True, exist_ok=True)
    camera = env.camera
    tmp = path.with_suffix(".tmp.mp4")
    with av.open(str(tmp), "w", format="mp4") as container:
        stream = container.add_stream("libx264", rate=Fraction(fps, 1))
        stream.width, stream.height, stream.pix_fmt = camera.width - camera.width % 2, camera.height - camera.height % 2, "yuv420p"
        stream.options = {"crf": "20", "preset": "veryfast"}
        for i, (c, q) in enumerate(zip(path_record["centers"], path_record["quats"])):
            image, _ = env.world.renderer.render(to_matrix(q), c, camera)
            frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image[:stream.height, :stream.width]), format="rgb24")
            frame.pts = i
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    tmp.replace(path)


def plot_start(world, records: list[dict], path: Path, title: str = "") -> None:
    """Top-down (over an orthographic map of the scene) and 3D view of every policy's path
    from one start; a cross marks a collision."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    path.parent.mkdir(parents=True, exist_ok=True)
    paths = [np.asarray(r["path"]["centers"]) for r in records]
    everything = np.concatenate(paths)
    lo, hi = everything[:, :2].min(0), everything[:, :2].max(0)
    centre = (lo + hi) / 2
    half = max(float((hi - lo).max()) / 2 + 15.0, 30.0)
    image, extent = world.renderer.top_down(centre, half, 200)
    fig = Figure(figsize=(10, 4.6), dpi=90)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 2, 1)
    ax.imshow(image, extent=extent, origin="upper")
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    colors = ["#e41a1c", "#377eb8", "#4daf4a", "#984ea3", "#ff7f00", "#a65628"]
    for k, (r, c) in enumerate(zip(records, paths)):
        col = colors[k % len(colors)]
        label = f"{r['policy']}{' (crash)' if r['collided'] else ''}"
        ax.plot(c[:, 0], c[:, 1], color=col, lw=1.8, label=label)
        ax3.plot(c[:, 0], c[:, 1], c[:, 2], color=col, lw=1.5)
        if r["collided"]:
            p = r["path"]["contact"]
            ax.plot(p[0], p[1], "x", color=col, ms=10, mew=2.5)
            ax3.scatter([p[0]], [p[1]], [p[2]], color=col, marker="x", s=60)
    ax.plot(paths[0][0, 0], paths[0][0, 1], "o", color="white", mec="black", ms=7, label="start")
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper right", fontsize=7)
    ax3.set_xlabel("x")
    ax3.set_ylabel("y")
    ax3.set_zlabel("z (m)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path)


# ---------------------------------------------------------------- the whole run

METRICS = (("collided", "collision", 100.0, "%"), ("dv", "Δv", 100.0, "%"), ("dw", "Δω", 100.0, "%"),
           ("flight_time_s", "flight time", 1.0, "s"), ("distance_m", "distance", 1.0, "m"),
           ("episode_s", "episode wall", 1.0, "s"))
"""(record field, column, factor, unit) of the report table."""

OBSTACLE_METRICS = (("passed", "passed the block", 100.0, "%"), ("open_side_turn", "to the open side", 100.0, "%"))
"""Metrics only start sets with a block have (a record without them leaves them out)."""
OBSTACLE_KEYS = {key for key, *_ in OBSTACLE_METRICS}

PAPER_TABLE_2 = {"RT-1 inspired (paper)": {"preference": 29.5, "collision": 33.7, "dv": 1.2, "dw": 18.4},
                 "DVGFormer (paper)": {"preference": 70.5, "collision": 15.2, "dv": 0.7, "dw": 16.8}}
"""The paper's Table 2 (%, Blender over 38 InfiniGen scenes and 7 city scans, 184 videos)."""


def summarize(records: list[dict], samples: int = 2000, seed: int = 0) -> dict:
    """Per policy: every metric's mean with a 95 % bootstrap interval; per kind: collision
    rate; and, against the first policy, the paired difference in collision rate."""
    policies = list(dict.fromkeys(r["policy"] for r in records))
    out = {"policies": {}, "by_kind": {}, "paired": {}}
    for p in policies:
        rs = [r for r in records if r["policy"] == p]
        out["policies"][p] = {"episodes": len(rs)}
        for key, _, factor, _ in METRICS + OBSTACLE_METRICS:
            values = [float(r[key]) * factor for r in rs if r.get(key) is not None]
            if values or key not in OBSTACLE_KEYS:
                m, lo, hi = bootstrap_ci(values, samples, seed)
                out["policies"][p][key] = {"mean": m, "low": lo, "high": hi}
        kinds = list(dict.fromkeys(r["kind"] for r in rs))
        out["by_kind"][p] = {k: 100.0 * float(np.mean([r["collided"] for r in rs if r["kind"] == k])) for k in kinds}
    base = policies[0] if policies else None
    index = {(r["policy"], r["scene"], r["start"]): r for r in records}
    for p in policies[1:]:
        pairs = [(index[(p, s, k)]["collided"], index[(base, s, k)]["collided"])
                 for (q, s, k) in index if q == p and (base, s, k) in index]
        diff = [100.0 * (float(a) - float(b)) for a, b in pairs]
        m, lo, hi = bootstrap_ci(diff, samples, seed)
        out["paired"][p] = {"against": base, "collision_difference": {"mean": m, "low": lo, "high": hi}, "pairs": len(pairs)}
    out["pairs"] = paired_differences(records, policies, samples, seed)
    return out


PAIRED_METRICS = (("collided", 100.0), ("dv", 100.0), ("dw", 100.0), ("flight_time_s", 1.0), ("passed", 100.0),
                  ("open_side_turn", 100.0))
"""(record field, factor) of the paired differences: collision, Δv, Δω, passed, open side in
percentage points, flight time in seconds (the last two only where the start set has them)."""


def paired_differences(records: list[dict], policies: list[str], samples: int = 2000, seed: int = 0) -> list[dict]:
    """For every pair (a, b) of policies, a before b in ``policies``: per metric the mean of
    a − b over the starts both flew (a start where either value is NaN is left out of that
    metric), with a 95 % bootstrap interval that resamples starts (a paired bootstrap:
    the starts' difficulty cancels). An interval that excludes 0 is a difference."""
    index = {(r["policy"], r["scene"], r["start"]): r for r in records}
    starts = list(dict.fromkeys((r["scene"], r["start"]) for r in records))
    out = []
    for i, a in enumerate(policies):
        for b in policies[i + 1:]:
            both = [(index[(a, *k)], index[(b, *k)]) for k in starts if (a, *k) in index and (b, *k) in index]
            row = {"a": a, "b": b, "starts": len(both)}
            for key, factor in PAIRED_METRICS:
                diff = [factor * (float(ra[key]) - float(rb[key])) for ra, rb in both
                        if ra.get(key) is not None and rb.get(key) is not None
                        and np.isfinite(float(ra[key])) and np.isfinite(float(rb[key]))]
                if not diff and key in OBSTACLE_KEYS:
                    continue
                m, lo, hi = bootstrap_ci(diff, samples, seed)
                row[key] = {"mean": m, "low": lo, "high": hi, "n": len(diff)}
            out.append(row)
    return out


def _cell(stat: dict, digits: int = 1) -> str:
    if not np.isfinite(stat["mean"]):
        return "–"

    def num(x: float) -> str:  # a difference of float dust reads 0.00, not -0.00
        text = f"{x:.{digits}f}"
        return text[1:] if text.startswith("-") and float(text) == 0 else text

    return f"{num(stat['mean'])} [{num(stat['low'])}, {num(stat['high'])}]"


def markdown_report(summary: dict, config: EvalConfig, command: str | None, timing: dict,
                    specs: dict | None = None, constant: dict | None = None) -> str:
    lines = ["# Closed-loop evaluation", ""]
    if command:
        lines += ["```", public_text(command), "```", ""]
    lines += [f"{config.scenes} evaluation scenes × {config.starts} starts (start set `{config.start_set}`), "
              f"{config.seconds:g} s episodes "
              f"({'FPV, 1.0' if config.fpv else 'non-FPV, 0.5'} m per unit), {config.resolution}, drone radius "
              f"{config.env_config().radius_m} m; the same starts for every policy. Means with 95 % bootstrap "
              f"intervals ({config.bootstrap} resamples) over episodes.", ""]
    if specs and any(label != spec for label, spec in specs.items()):
        lines += ["Policies: " + "; ".join(f"`{label}` = `{spec}`" for label, spec in specs.items() if label != spec),
                  ""]
    if constant:
        lines += [f"`constant` flies the mean motion {constant['motion_text']} every step, blind "
                  f"(from {constant['source']}).", ""]
    shown = METRICS + tuple(m for m in OBSTACLE_METRICS if any(m[0] in st for st in summary["policies"].values()))
    header = "| policy | episodes | " + " | ".join(f"{name} ({unit})" for _, name, _, unit in shown) + " |"
    lines += [header, "|" + "---|" * (2 + len(shown))]
    for p, stats in summary["policies"].items():
        cells = [_cell(stats[key], 2 if key in ("dv", "dw", "episode_s") else 1) if key in stats else "–"
                 for key, *_ in shown]
        lines.append(f"| {p} | {stats['episodes']} | " + " | ".join(cells) + " |")
    for name, row in PAPER_TABLE_2.items():
        lines.append(f"| {name} | 184 | {row['collision']} | {row['dv']} | {row['dw']} | "
                     + " | ".join("–" for _ in shown[3:]) + " |")
    if summary.get("pairs"):
        extra = [(key, name) for key, name, *_ in OBSTACLE_METRICS if any(key in d for d in summary["pairs"])]
        lines += ["", "Paired differences a − b over the same starts (collision, Δv, Δω"
                  + "".join(f", {name}" for _, name in extra) + " in percentage points, "
                  "flight time in s), mean [95 % paired bootstrap interval]; ✱ where the interval excludes 0:", "",
                  "| a − b | starts | collision | Δv | Δω | flight time |" + "".join(f" {name} |" for _, name in extra),
                  "|---|---|---|---|---|---|" + "---|" * len(extra)]

        def marked(stat, digits):
            sig = np.isfinite(stat["low"]) and (stat["low"] > 1e-9 or stat["high"] < -1e-9)  # not float dust
            return _cell(stat, digits) + (" ✱" if sig else "")

        for d in summary["pairs"]:
            lines.append(f"| {d['a']} − {d['b']} | {d['starts']} | {marked(d['collided'], 1)} | "
                         f"{marked(d['dv'], 2)} | {marked(d['dw'], 2)} | {marked(d['flight_time_s'], 2)} |"
                         + "".join(f" {marked(d[key], 1)} |" if key in d else " – |" for key, _ in extra))
    kinds = list(dict.fromkeys(k for per in summary["by_kind"].values() for k in per))
    if kinds:
        lines += ["", "Collision rate (%) by scene type:", "",
                  "| policy | " + " | ".join(kinds) + " |", "|" + "---|" * (1 + len(kinds))]
        for p, per in summary["by_kind"].items():
            lines.append(f"| {p} | " + " | ".join(f"{per.get(k, float('nan')):.0f}" for k in kinds) + " |")
    lines += ["", "Definitions (docs/SIMULATOR.md): collision = the 0.3-m sphere swept along a 15-fps step "
              "touches the scene; Δv = max_t ‖v_{t+1} − v_t‖ / mean_t ‖v_t‖ and Δω = max_t ‖ω_{t+1} − ω_t‖ / "
              "max(mean_t ‖ω_t‖, 1°/s) over the local 15-fps motions of the flown path (the paper's Table 2 "
              "reports the maximum relative change without a formula); flight time = seconds before the first "
              "contact; passed (start sets with a block) = no contact and the last position beyond the block's "
              "far face, along the start's heading; to the open side (wall-ahead) = it ended ≥ 1 m to the side "
              "where the wall is open.", "",
              f"Wall time {timing['wall_s']:.1f} s for {timing['episodes']} episodes on "
              + (f"{timing['executor']['workers']} Dask worker(s) ({timing['executor']['scheduler']}), "
                 if "executor" in timing else f"{config.jobs} worker(s), ") +
              f"{timing['scene_load_s_total']:.1f} s of it building scenes; {timing['episode_s_mean']:.2f} s wall, "
              f"{timing['episode_cpu_s_mean']:.2f} CPU-s per episode (scene build excluded; target: < 2 s for a "
              "10-s episode on one core).", ""]
    return "\n".join(lines)


def dask_run_starts(policies, episodes, config: EvalConfig, out_dir: str | None, scheduler: str | None,
                    cluster_info: dict):
    """``run_start`` of every episode as dask.distributed tasks, results as they finish:
    on the cluster at ``scheduler`` (e.g. ``tcp://10.0.0.5:8786``), else on a LocalCluster
    of ``config.jobs`` single-threaded worker processes bound to 127.0.0.1 (embreex holds
    the GIL: threads would not overlap). ``pure=False``: a task is never deduplicated away.
    The workers write the plots and videos under ``out_dir`` themselves, so a remote
    cluster needs ``out_dir`` on a filesystem it shares (``--no-plots`` otherwise). Fills
    ``cluster_info`` with the scheduler's address and its number of workers."""
    from distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler:
        try:
            client = Client(scheduler, timeout="30s")
        except (OSError, TimeoutError) as exc:
            raise ConnectionError(f"cannot reach the dask scheduler {scheduler}: {exc}") from None
        try:  # tasks would wait for ever on a cluster without workers
            client.wait_for_workers(1, timeout=60)
        except TimeoutError:
            client.close()
            raise ConnectionError(f"the dask scheduler {scheduler} has no workers (waited 60 s)") from None
    else:
        cluster = LocalCluster(n_workers=max(1, config.jobs), threads_per_worker=1, processes=True,
                               host="127.0.0.1", dashboard_address="127.0.0.1:0")
        client = Client(cluster)
    try:
        cluster_info.update(scheduler=client.scheduler.address,
                            workers=len(client.scheduler_info().get("workers", {})))
        futures = [client.submit(run_start, policies, sid, k, config, out_dir, pure=False,
                                 key=f"run_start-{sid}-{k}-{uuid.uuid4().hex[:8]}") for sid, k in episodes]
        for future in as_completed(futures):
            yield future.result()
            future.release()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


def with_constant(labelled: list[tuple[str, str]], config: EvalConfig) -> tuple[list[tuple[str, str]], dict | None]:
    """The (label, spec) list with the ``constant`` row resolved (added last when absent and
    ``config.constant``), and what it flies: its mean motion comes from
    ``config.constant_stats``, else the first learned policy whose name has a registered
    ``motion_mean`` reader (its checkpoint's statistics), else ``SYNTH_MEAN_MOTION``. A
    ``constant:SOURCE`` the user gave, unlabelled, is that row, kept as given; a labelled
    one (``blind=constant:…``, a checkpoint's own mean motion flown blind) is another
    policy beside it. Labels must be unique."""
    seen: dict[str, str] = {}
    for label, spec in labelled:
        if label in seen:
            raise ValueError(f"two policies are labelled {label!r} ({seen[label]} and {spec}): name them, "
                             f"e.g. --policy NAME={spec}")
        seen[label] = spec
    bare = [i for i, (_, spec) in enumerate(labelled) if spec == "constant"]
    given = seen.get("constant", "").startswith("constant:")
    if not bare and (given or not config.constant):
        return labelled, None
    if config.constant_stats:
        motion, source = mean_motion_of(config.constant_stats), f"{public_path(config.constant_stats)}"
    else:
        motion, source = tuple(SYNTH_MEAN_MOTION), "sim.heuristics.SYNTH_MEAN_MOTION, the mean of a synthetic set"
        for label, spec in labelled:
            name, _, arg = spec.partition(":")
            if name in MOTION_MEANS and arg:
                motion, source = tuple(float(x) for x in MOTION_MEANS[name](arg)), f"the statistics of {label}'s checkpoint"
                break
    spec = "constant:" + ",".join(repr(float(x)) for x in motion)
    labelled = list(labelled)
    if bare:
        for i in bare:
            labelled[i] = (labelled[i][0], spec)
    else:
        if "constant" in seen:
            raise ValueError("a policy other than constant is labelled 'constant'")
        labelled.append(("constant", spec))
    text = "(" + ", ".join(f"{c} {x:+.3f}" for c, x in zip(("vx", "vy", "vz", "wx", "wy", "wz"), motion)) + ")"
    return labelled, {"motion": list(map(float, motion)), "source": source, "motion_text": text}


def evaluate(policy_specs: list[str], config: EvalConfig | None = None, out_dir: str | Path | None = None,
             progress: bool = True, command: str | None = None, executor: str = "local",
             scheduler: str | None = None) -> dict:
    """Fly every policy over the configured episodes; write ``report.json``, ``report.md``
    and per-start plots (and videos) under ``out_dir``. Returns the report.

    ``executor``: ``"local"`` (joblib processes, ``config.jobs`` of them) or ``"dask"``
    (``dask_run_starts``: the cluster at ``scheduler``, else a LocalCluster); both fly
    the same episodes to the same records (timings aside)."""
    from joblib import Parallel, delayed
    from tqdm import tqdm

    if executor not in ("local", "dask"):
        raise ValueError(f"unknown executor {executor!r} (choose local or dask)")
    if scheduler and executor != "dask":
        raise ValueError("a dask scheduler address needs executor='dask'")
    config = config or EvalConfig()
    if config.start_set not in START_SETS:
        raise ValueError(f"unknown start set {config.start_set!r}; one of {', '.join(START_SETS)}")
    labelled, constant = with_constant([parse_policy(text) for text in policy_specs], config)
    policies = [(label, *resolve_policy(spec)) for label, spec in labelled]
    specs = {label: public_text(spec) for label, spec in labelled}
    if constant:
        specs["constant"] = f"constant ({constant['source']})"
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
    episodes = config.episodes()
    started = time.perf_counter()
    run, units = run_start, episodes  # a task: one start (sid, k), every policy
    if config.batch > 1:  # a task: `batch` starts at once (sim.vector)
        if executor == "dask":
            raise ValueError("batched episodes (batch > 1) run on the local executor only")
        from sim.vector import batches, run_starts_batched

        run, units = run_starts_batched, batches(episodes, config.batch)
    tasks = (delayed(run)(policies, *unit, config, str(out_dir) if out_dir else None) for unit in units)
    cluster_info: dict = {}
    if executor == "dask":
        results = dask_run_starts(policies, episodes, config, str(out_dir) if out_dir else None, scheduler,
                                  cluster_info)
    elif config.jobs == 1:
        results = (run(policies, *unit, config, str(out_dir) if out_dir else None) for unit in units)
    else:
        results = Parallel(n_jobs=config.jobs, return_as="generator_unordered")(tasks)
    records = []
    for chunk in tqdm(results, total=len(units), desc="starts", disable=not progress):
        records.extend(chunk)
    order = {label: i for i, (label, *_) in enumerate(policies)}
    records.sort(key=lambda r: (order[r["policy"]], r["scene"], r["start"]))
    wall = time.perf_counter() - started
    summary = summarize(records, config.bootstrap)
    timing = {"wall_s": wall, "episodes": len(records),
              "episode_s_mean": float(np.mean([r["episode_s"] for r in records])) if records else float("nan"),
              "episode_cpu_s_mean": float(np.mean([r["episode_cpu_s"] for r in records])) if records else float("nan"),
              "scene_load_s_total": float(sum(r["scene_load_s"] for r in records if r["policy"] == policies[0][0]))}
    if executor == "dask":  # only then: a joblib run's report stays as it was
        timing["executor"] = {"kind": "dask", **cluster_info}
    learned = [label for label, factory, _ in policies if factory not in HEURISTIC_FACTORIES]
    public_config = json_safe(asdict(config))
    if public_config.get("constant_stats"):
        public_config["constant_stats"] = public_path(public_config["constant_stats"])
    report = {"config": public_config, "policies": [label for label, *_ in policies], "policy_specs": specs,
              "learned": learned, "constant": constant, "summary": summary,
              "paper_table_2": PAPER_TABLE_2, "timing": timing, "episodes": records}
    if out_dir is not None:
        (out_dir / "report.json").write_text(json.dumps(json_safe(report), indent=1, allow_nan=False))
        (out_dir / "report.md").write_text(markdown_report(summary, config, command, timing, specs, constant))
    return report
