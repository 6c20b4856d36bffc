"""Flight simulator throughput on one core. Writes bench/results/sim.json.

    .venv/bin/python bench/sim.py [--scenes 11] [--episodes 2] [--synth-flights 10]

Per resolution (168×294, 225×400), over evaluation scenes of every kind at the default
size (480 m, 2-m cells):

- renderer: RGB + depth frames per second (``SceneRenderer.render``);
- environment: ``env.step`` per second (one 3-fps frame: five 15-fps motions, five
  swept-sphere checks, one render) and 15-fps motion steps per second;
- episode: a 10-s episode (150 steps, 31 renders) of the straight and orbit heuristics,
  against the target of < 2 s on one core; scene build (mesh + Embree + baked light +
  fcl BVH) reported apart, since it is paid once per scene, not per episode;
- collision: µs per capsule query (free steps and steps near a surface), and per
  ``first_contact`` (a crash: bisection to 1 mm);
- synth: seconds per 10-s synthetic flight, and the 1,000-flight estimate on 2 cores
  (target < 30 min).

CPU seconds of this one process (``time.process_time``), pinned to one core, one BLAS thread.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
if hasattr(os, "sched_setaffinity"):
    os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})

import numpy as np  # noqa: E402

from poses.quaternion import to_matrix  # noqa: E402
from sim.env import DroneEnv, EnvConfig, load_world  # noqa: E402
from sim.evaluate import run_episode  # noqa: E402
from sim.heuristics import OrbitPolicy, StraightPolicy  # noqa: E402
from sim.render import make_camera  # noqa: E402
from sim.scenes import scene_ids  # noqa: E402

RESOLUTIONS = ("168x294", "225x400")
EPISODE_TARGET_S = 2.0


def bench_scene_build(scene) -> dict:
    import sim.env as env_module

    env_module._WORLDS.clear()
    t = time.process_time()
    world = load_world(scene)
    build = time.process_time() - t
    t = time.process_time()
    world.collider.mesh_object  # noqa: B018 - builds the fcl BVH
    bvh = time.process_time() - t
    return {"scene": str(scene), "triangles": world.scene.triangles, "build_s": build, "bvh_s": bvh}, world


def bench_render(world, resolution: str, frames: int) -> float:
    env = DroneEnv(EnvConfig(resolution=resolution))
    env.reset(options={"scene": world.scene.id, "start": 0})
    centers, quats = env.trajectory()
    camera = make_camera(resolution)
    R = to_matrix(quats[0])
    world.renderer.render(R, centers[0], camera)
    t = time.process_time()
    for i in range(frames):
        yaw = 0.05 * i
        Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        world.renderer.render(Rz @ R, centers[0], camera)
    return frames / (time.process_time() - t)


def bench_collision(world, rng, n: int = 400) -> dict:
    collider = world.collider
    env = DroneEnv(EnvConfig())
    free, near = [], []
    for k in range(n // 40):
        env.reset(options={"scene": world.scene.id, "start": 100 + k})
        c = env.trajectory()[0][0]
        for _ in range(20):
            d = rng.normal(size=3)
            free.append((c, c + 0.667 * d / np.linalg.norm(d)))
    surface = np.c_[rng.uniform(-150, 150, (n, 2)), np.zeros(n)]
    down = world.renderer.cast(surface + [0, 0, 1000.0], np.tile([0, 0, -1.0], (n, 1)))
    for p, t in zip(surface, down.t):
        if np.isfinite(t):
            a = np.array([p[0], p[1], 1000.0 - t + rng.uniform(0.1, 0.9)])
            d = rng.normal(size=3)
            near.append((a, a + 0.667 * d / np.linalg.norm(d)))
    collider.segment_hits(*free[0])
    out = {}
    for name, segs in (("free", free), ("near_surface", near)):
        t = time.perf_counter()
        hit = sum(collider.segment_hits(a, b) for a, b in segs)
        out[f"capsule_{name}_us"] = 1e6 * (time.perf_counter() - t) / len(segs)
        out[f"capsule_{name}_hit_fraction"] = hit / len(segs)
    crashes = [(a, b) for a, b in near if collider.segment_hits(a, b)][:50]
    t = time.perf_counter()
    for a, b in crashes:
        collider.first_contact(a, b)
    out["first_contact_us"] = 1e6 * (time.perf_counter() - t) / max(len(crashes), 1)
    return out


def bench_env(world, resolution: str, seconds: float = 10.0, episodes: int = 2) -> dict:
    env = DroneEnv(EnvConfig(resolution=resolution, seconds=seconds))
    steps = frames = 0
    episode_s = []
    t_all = time.process_time()
    for k in range(episodes):
        for policy in (StraightPolicy(), OrbitPolicy()):
            t = time.process_time()
            record = run_episode(env, policy, world.scene.id, k)
            episode_s.append({"policy": type(policy).__name__, "cpu_s": time.process_time() - t,
                              "steps": record["steps"] + (1 if record["collided"] else 0),
                              "collided": record["collided"]})
            steps += episode_s[-1]["steps"]
            frames += -(-episode_s[-1]["steps"] // 5)
    total = time.process_time() - t_all
    full = [e["cpu_s"] for e in episode_s if not e["collided"]]
    return {"env_steps_per_s": frames / total, "motion_steps_per_s": steps / total,
            "episode_cpu_s_10s_uncrashed": full, "episodes": episode_s}


def bench_synth(flights: int) -> dict:
    import tempfile

    from sim.synth import SynthConfig, synthesize

    with tempfile.TemporaryDirectory() as tmp:
        config = SynthConfig(flights=flights, flights_per_scene=flights, jobs=1)
        t = time.process_time()
        synthesize(tmp, config, progress=False, log=lambda *a: None)
        cpu_s = time.process_time() - t
    per_flight = cpu_s / flights
    return {"flights": flights, "cpu_s": cpu_s, "cpu_s_per_10s_flight": per_flight,
            "estimate_1000_flights_2_cores_min": 1000 * per_flight / 2 / 60, "target_min": 30}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=11, help="evaluation scenes (kinds in turn)")
    parser.add_argument("--frames", type=int, default=30, help="frames per scene for the renderer rate")
    parser.add_argument("--episodes", type=int, default=1, help="starts per scene (× straight and orbit)")
    parser.add_argument("--synth-flights", type=int, default=10, help="0 skips the synth measurement")
    parser.add_argument("--out", default=str(ROOT / "bench" / "results" / "sim.json"))
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    rows = []
    for scene in scene_ids("eval", args.scenes):
        build, world = bench_scene_build(scene)
        row = dict(build)
        for res in RESOLUTIONS:
            row[f"render_fps_{res}"] = bench_render(world, res, args.frames)
            row[f"env_{res}"] = bench_env(world, res, episodes=args.episodes)
        row.update(bench_collision(world, rng))
        rows.append(row)
        print(f"{scene}: {row['triangles']} tris, build {row['build_s']:.2f} s + BVH {row['bvh_s']:.2f} s, "
              + ", ".join(f"{res} {row[f'render_fps_{res}']:.0f} fps, env {row[f'env_{res}']['env_steps_per_s']:.1f} steps/s"
                          for res in RESOLUTIONS)
              + f", capsule {row['capsule_free_us']:.0f}/{row['capsule_near_surface_us']:.0f} µs", flush=True)

    def med(key, sub=None):
        vals = [r[key][sub] if sub else r[key] for r in rows]
        return float(np.median(vals))

    summary = {"scene_build_s": med("build_s"), "bvh_build_s": med("bvh_s"),
               "capsule_free_us": med("capsule_free_us"), "capsule_near_surface_us": med("capsule_near_surface_us"),
               "first_contact_us": med("first_contact_us")}
    for res in RESOLUTIONS:
        summary[f"render_fps_{res}"] = med(f"render_fps_{res}")
        summary[f"env_steps_per_s_{res}"] = med(f"env_{res}", "env_steps_per_s")
        summary[f"motion_steps_per_s_{res}"] = med(f"env_{res}", "motion_steps_per_s")
        full = [s for r in rows for s in r[f"env_{res}"]["episode_cpu_s_10s_uncrashed"]]
        summary[f"episode_cpu_s_10s_{res}"] = {"median": float(np.median(full)) if full else None,
                                               "max": float(np.max(full)) if full else None, "n": len(full),
                                               "target_s": EPISODE_TARGET_S,
                                               "meets_target": bool(full) and float(np.max(full)) < EPISODE_TARGET_S}
    if args.synth_flights:
        summary["synth"] = bench_synth(args.synth_flights)
    result = {"machine": {"platform": platform.platform(), "python": platform.python_version(),
                          "cpus_visible": os.cpu_count(), "pinned_to_one_core": hasattr(os, "sched_setaffinity"),
                          "load_avg": os.getloadavg()},
              "when": time.strftime("%Y-%m-%d %H:%M:%S"), "summary": summary, "scenes": rows}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1, default=float))
    print(json.dumps(summary, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
