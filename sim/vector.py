"""Batched episodes: a learned policy flies N episodes at once.

On a CPU, decoding one path is a long chain of tiny matrix products (one transformer call
per token, batch 1): its cost is per call, not per row. Flying N episodes together makes
every call carry N rows — one decoder call per token for all of them, each episode with
its own KV-cache rows, and the backbones once per frame on the N new images — for about
the price of one (bench/evaluate.py measures it).

    batch = EnvBatch(env_config, n)
    records = run_episodes(batch, policy, [{"scene": world, "start": k, "pose": pose}, …])

A batched policy has, besides ``sim.policy.Policy``'s methods (duck-typed, as there):

- ``reset_batch(observations, fpv)``: start len(observations) episodes; they are the
  policy's next episodes in order, so row i is what the i-th of as many ``reset`` calls
  would fly (``train.infer.LearnedPolicy``: the ``<Cond>`` noise of episode k is drawn
  from the seed and k);
- ``select_actions(observations)`` → (B, 5, 6): the next motions of the B live episodes;
- ``keep(rows)``: only these rows go on (the others' episodes ended: they leave the batch).

Every row is computed as it would be alone, so the records equal ``run_episode``'s to
float rounding (``tests/test_sim_batched.py``: actions to 1e-5). Policies without these
methods (the heuristics: nothing to batch) fly their episodes one at a time.
"""
from __future__ import annotations

import time

import numpy as np

from pipeline.threads import policy_threads, set_threads, thread_budget
from sim.env import DroneEnv, EnvConfig, load_world
from sim.starts import episode_start


def is_batched(policy) -> bool:
    """Whether ``policy`` flies episodes in batches (``reset_batch``, ``select_actions``, ``keep``)."""
    return all(callable(getattr(policy, name, None)) for name in ("reset_batch", "select_actions", "keep"))


class EnvBatch:
    """N ``DroneEnv``s of one configuration, reset and stepped together; ``live`` holds the
    episodes (indices into ``envs``) that have not ended, in the policy's row order."""

    def __init__(self, config: EnvConfig, n: int):
        self.envs = [DroneEnv(config) for _ in range(n)]
        self.live: list[int] = []
        self.observations: list[dict | None] = [None] * n

    def reset(self, options: list[dict]) -> list[dict]:
        """Every episode from its ``options`` (``DroneEnv.reset``'s: scene, start, pose)."""
        if len(options) != len(self.envs):
            raise ValueError(f"{len(options)} episode options for {len(self.envs)} environments")
        self.observations = [env.reset(options=o)[0] for env, o in zip(self.envs, options)]
        self.live = list(range(len(self.envs)))
        return self.observations

    def live_observations(self) -> list[dict]:
        return [self.observations[i] for i in self.live]

    def step(self, actions: np.ndarray) -> list[int]:
        """One action (5, 6) per live episode, in ``live`` order; returns the rows that go on.
        An episode ends on a collision, at its length, or on a non-finite action (as in
        ``run_episode``: NaN poses never collide, so flying on would count it as safe)."""
        if len(actions) != len(self.live):
            raise ValueError(f"{len(actions)} actions for {len(self.live)} live episodes")
        self.ended: list[tuple[int, str | None]] = []  # (episode, invalid action) that ended in this step
        rows = []
        for row, (i, action) in enumerate(zip(self.live, actions)):
            env = self.envs[i]
            if not np.isfinite(np.asarray(action, float)).all():
                self.ended.append((i, f"non-finite action at step {len(env.trajectory()[0]) - 1}"))
                continue
            self.observations[i], _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                self.ended.append((i, None))
            else:
                rows.append(row)
        self.live = [self.live[r] for r in rows]
        return rows

    def close(self) -> None:
        for env in self.envs:
            env.close()


def run_episodes(batch: EnvBatch, policy, options: list[dict]) -> list[dict]:
    """Fly one episode per environment of ``batch`` with a batched ``policy``; the records
    are ``sim.evaluate.run_episode``'s, in ``options`` order. ``episode_s`` is the wall
    time from the batch's start to the episode's end; ``episode_cpu_s`` and ``policy_s``
    are the batch's shares (its total over its episodes), as episodes share every call."""
    from sim.evaluate import episode_record

    started, cpu_started = time.perf_counter(), time.process_time()
    n = len(options)
    observations = batch.reset(options)
    policy.reset_batch(observations, fpv=batch.envs[0].config.fpv)
    invalid: list[str | None] = [None] * n
    ended_s = [0.0] * n
    policy_s = 0.0
    while batch.live:
        t = time.perf_counter()
        actions = policy.select_actions(batch.live_observations())
        policy_s += time.perf_counter() - t
        rows = batch.step(actions)
        for i, why in batch.ended:
            invalid[i], ended_s[i] = why, time.perf_counter() - started
        if batch.live and len(rows) < len(actions):
            policy.keep(rows)
    cpu_s = time.process_time() - cpu_started
    records = []
    for i, (env, o) in enumerate(zip(batch.envs, options)):
        record = episode_record(env, o["start"], invalid[i], ended_s[i], cpu_s / n, policy_s / n)
        record["batch"] = n
        records.append(record)
    return records


def batches(episodes: list, size: int) -> list[tuple[list]]:
    """The episodes in consecutive groups of ``size`` (scene-major order keeps a group on
    few scenes), each as the argument tuple of one ``run_starts_batched`` task."""
    return [(episodes[i:i + size],) for i in range(0, len(episodes), max(1, int(size)))]


def run_starts_batched(policies, starts, config, out_dir: str | None) -> list[dict]:
    """``sim.evaluate.run_start`` for a group of starts ``[(scene, start), …]`` (one task):
    every batched policy flies them all at once, the others one at a time; the same
    records, plots and videos as one ``run_start`` per start."""
    from sim.evaluate import _policy, finish_record, finish_start, run_episode

    env_config = config.env_config()
    prepared = []  # per start: scene, start, world (with its obstacle), pose, placed, scene build seconds
    for scene, start in starts:
        t = time.perf_counter()
        world = load_world(scene, env_config.scene, env_config.shading, env_config.radius_m)
        world, pose, placed = episode_start(world, scene, start, env_config.fpv, config.start_set, env_config.start)
        prepared.append((scene, start, world, pose, placed, time.perf_counter() - t))
    per_start: list[list[dict]] = [[] for _ in prepared]
    for label, factory, arg in policies:
        policy = _policy(label, factory, arg)
        if is_batched(policy):
            set_threads(policy_threads(thread_budget(config.jobs)))
            batch = EnvBatch(env_config, len(prepared))
            records = run_episodes(batch, policy, [{"scene": w, "start": k, "pose": p} for _, k, w, p, _, _ in prepared])
            envs = batch.envs
        else:
            envs = [DroneEnv(env_config) for _ in prepared]
            records = [run_episode(env, policy, w, k, pose=p) for env, (_, k, w, p, _, _) in zip(envs, prepared)]
        for j, (record, env, (scene, start, _, _, placed, load_s)) in enumerate(zip(records, envs, prepared)):
            per_start[j].append(finish_record(record, label, env, scene, start, config, out_dir, load_s, placed))
            env.close()
    out = []
    for records, (scene, start, world, *_) in zip(per_start, prepared):
        out += finish_start(world, records, scene, start, config, out_dir)
    return out
