"""A reactive planner for synthetic flights: fly an intention, look ahead with the
simulator's own swept-sphere test, turn, climb or slow to keep a clearance, then resume.

Why (issue 19): flights that are fixed shapes, redrawn whenever they would hit something,
never show a drone reacting to a tree or a building, so no model can learn to. Here each
15-fps step

1. asks the flight type for its intention: a heading, a climb angle and a speed
   (``Intent``; e.g. "straight on at 7 m/s, 5 m above the ground");
2. looks ahead along the intended motion with a capsule of ``clearance_m`` radius and
   ``look_ahead_s`` seconds of travel (``SweptSphereCollider.segment_hits``, the same exact
   test that decides a collision in the environment);
3. when that capsule is blocked, picks the cheapest free manoeuvre — a turn left or
   right, a climb, or both, else slowing down (a shorter look-ahead), preferring one that
   is also free ``look_far_s`` ahead — and holds it while the way stays blocked;
4. once the intended direction is free again, lets the manoeuvre decay (time constant
   ``resume_s``): the flight resumes its intention;
5. moves the drone with bounded turn, climb and speed rates (no jumps: the pipeline's
   speed-ratio rule and a smooth Δv hold).

The result is the world path and the steps on which a manoeuvre was active
(``Plan.avoiding``); the flight type then points the camera.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from poses import FPS


@dataclass(frozen=True)
class PlannerConfig:
    """How far the planner looks and how hard it may manoeuvre."""

    look_ahead_s: float = 2.0
    """Seconds of travel the look-ahead capsule covers (at 8 m/s: 16 m)."""
    look_ahead_min_m: float = 10.0
    look_far_s: float = 5.0
    """When the way is blocked, a manoeuvre whose capsule is also free this many seconds
    ahead is preferred: the end a wall is open at, not the first gap a short look finds
    (which can lead along the wall to its far end)."""
    clearance_m: float = 2.0
    """Radius of the look-ahead capsule: the clearance the planner keeps (the flight's own
    validity check sweeps a 1-m sphere, ``SynthConfig.clearance_m``)."""
    turns_deg: tuple = (15.0, 30.0, 45.0, 60.0, 90.0, 120.0)
    climbs_deg: tuple = (12.0, 25.0, 40.0)
    slow_factor: float = 0.55
    """Speed factor when no turn or climb is free at full speed (the look-ahead shrinks with it)."""
    yaw_rate_deg_s: float = 60.0
    climb_rate_deg_s: float = 40.0
    accel_mps2: float = 3.0
    resume_s: float = 1.2
    max_climb_deg: float = 45.0


@dataclass
class Intent:
    """What a flight type wants at one step (world frame)."""

    heading: float
    """Yaw of the velocity, radians (0 = +x, counter-clockwise)."""
    climb: float
    """Elevation of the velocity, radians (positive: up)."""
    speed: float
    """Metres per second."""


@dataclass
class State:
    """The drone at one step, as the planner integrates it."""

    t: float
    position: np.ndarray
    heading: float
    climb: float
    speed: float


@dataclass
class Plan:
    """A planned flight: 15-fps positions and the motion at each."""

    centers: np.ndarray
    headings: np.ndarray
    climbs: np.ndarray
    speeds: np.ndarray
    avoiding: np.ndarray
    """(N,) bool: a manoeuvre (turn, climb or slow-down) was active at this step."""
    events: list = field(default_factory=list)
    """One dict per manoeuvre started: step, kind ("turn", "climb", "turn+climb", "slow"), offsets."""


def direction(heading: float, climb: float) -> np.ndarray:
    c = math.cos(climb)
    return np.array([c * math.cos(heading), c * math.sin(heading), math.sin(climb)])


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _toward(value: float, target: float, step: float) -> float:
    return value + max(-step, min(step, target - value))


class ReactivePlanner:
    """Plans one flight through a world's collider (``sim.collision.SweptSphereCollider``)."""

    def __init__(self, collider, config: PlannerConfig = PlannerConfig()):
        self.collider, self.config = collider, config
        c = config
        options = [(s * math.radians(t), 0.0) for t in c.turns_deg for s in (1, -1)]
        options += [(0.0, math.radians(u)) for u in c.climbs_deg]
        options += [(s * math.radians(t), math.radians(u)) for t in c.turns_deg[:3] for s in (1, -1)
                    for u in c.climbs_deg[:2]]
        # cheapest first: a climb costs a little more than a turn of the same angle
        self._options = sorted(options, key=lambda o: abs(o[0]) + 1.3 * o[1])

    def _free(self, p: np.ndarray, heading: float, climb: float, speed: float, radius: float,
              seconds: float | None = None) -> bool:
        c = self.config
        length = max(c.look_ahead_min_m, (c.look_ahead_s if seconds is None else seconds) * speed)
        return not self.collider.segment_hits(p, p + length * direction(heading, climb), radius)

    def fly(self, start: np.ndarray, heading: float, speed: float, intent_fn, steps: int) -> Plan:
        """``steps`` 15-fps positions from ``start``; ``intent_fn(state) → Intent`` each step."""
        c = self.config
        dt = 1.0 / FPS
        max_climb = math.radians(c.max_climb_deg)
        state = State(0.0, np.asarray(start, float).copy(), heading, 0.0, speed)
        offset = (0.0, 0.0, 1.0)  # heading offset, climb offset, speed factor
        decay = math.exp(-dt / c.resume_s)
        centers, headings, climbs, speeds, avoiding, events = [], [], [], [], [], []
        for step in range(steps):
            centers.append(state.position.copy())
            headings.append(state.heading)
            climbs.append(state.climb)
            speeds.append(state.speed)
            want = intent_fn(state)
            p = state.position
            radius = c.clearance_m
            if self.collider.sphere_hits(p, radius):  # already closer than the clearance: keep what is left
                radius = max(0.2, 0.8 * self.collider.distance(p))

            def free(o, seconds=None):
                return self._free(p, want.heading + o[0], float(np.clip(want.climb + o[1], -max_climb, max_climb)),
                                  want.speed * o[2], radius, seconds)

            relaxed = (offset[0] * decay, offset[1] * decay, 1.0 - (1.0 - offset[2]) * decay)
            if abs(relaxed[0]) < 0.01 and abs(relaxed[1]) < 0.01 and relaxed[2] > 0.99:
                relaxed = (0.0, 0.0, 1.0)
            if free(relaxed):
                new = relaxed
            elif free(offset):
                new = offset
            else:
                new = None
                # keep turning the way we already turn: no left-right dithering
                side = math.copysign(1.0, offset[0]) if abs(offset[0]) > 1e-6 else 0.0
                ordered = sorted(self._options, key=lambda o: abs(o[0]) + 1.3 * o[1]
                                 + (0.5 if side and o[0] * side < 0 else 0.0))
                for k in (1.0, c.slow_factor):
                    for far in (True, False):
                        for dh, dc in ordered:
                            if free((dh, dc, k)) and (not far or free((dh, dc, k), c.look_far_s)):
                                new = (dh, dc, k)
                                break
                        if new is not None:
                            break
                    if new is not None:
                        break
                if new is None:  # boxed in: slow right down and climb (the validity check decides)
                    new = (offset[0], math.radians(c.climbs_deg[-1]), 0.3)
                was = abs(offset[0]) > 1e-6 or offset[1] > 1e-6 or offset[2] < 1 - 1e-6
                if not was or (new[0] * offset[0] < 0):
                    kind = ("turn+climb" if new[0] and new[1] else "turn" if new[0] else "climb" if new[1] else "slow")
                    events.append({"step": step, "kind": kind, "turn_deg": math.degrees(new[0]),
                                   "climb_deg": math.degrees(new[1]), "speed_factor": new[2]})
            offset = new
            avoiding.append(abs(offset[0]) > 1e-6 or offset[1] > 1e-6 or offset[2] < 1 - 1e-6)
            target_heading = want.heading + offset[0]
            target_climb = float(np.clip(want.climb + offset[1], -max_climb, max_climb))
            max_turn = math.radians(c.yaw_rate_deg_s) * dt
            state.heading += max(-max_turn, min(max_turn, _wrap(target_heading - state.heading)))
            state.climb = _toward(state.climb, target_climb, math.radians(c.climb_rate_deg_s) * dt)
            state.speed = _toward(state.speed, want.speed * offset[2], c.accel_mps2 * dt)
            state.position = p + state.speed * dt * direction(state.heading, state.climb)
            state.t += dt
        return Plan(np.array(centers), np.array(headings), np.array(climbs), np.array(speeds),
                    np.array(avoiding, bool), events)
