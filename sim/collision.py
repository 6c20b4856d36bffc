"""Collision of the drone with the scene: an exact swept-sphere test per 15-fps step.

The drone is a sphere of radius r (default 0.3 m) around the camera centre. Between two
15-fps poses the centre moves along a straight segment (``poses.path.integrate`` adds
``R v`` in one step; the rotation does not move a sphere about its own centre), so the
volume the drone sweeps in one step is exactly a **capsule**: the segment, radius r. The
step collides iff that capsule intersects a triangle of the scene mesh.

Why this and not the alternatives:

- The release casts 6 rays along the camera axes at 0.5 m: it misses every obstacle that
  is not on an axis (a diagonal wire) and everything between two checks.
- A probe of a few dozen rays under-reports near its radius (SIM-NOTES: 34 of 658 true
  contacts missed at r = 0.5 m) and still samples the segment.
- python-fcl's ``continuousCollide`` is conservative advancement between two poses of a
  moving shape; for a sphere translating along a segment its answer is the capsule's, at
  a higher price and with an iteration tolerance.
- A capsule against a BVH of the mesh in python-fcl (``fcl.collide``) is one exact query
  per step (GJK on each candidate triangle), 5–15 µs here (≈ 60 µs for a sphere on a
  busy machine, SIM-NOTES), independent of the speed: no tunnelling at 10 m/s (0.67 m
  a step) or at any speed, and thin or diagonal obstacles are hit whenever the capsule
  reaches them.

Touching (distance exactly r) is no collision; any overlap is. ``first_contact`` finds
where along the segment the sphere first touches (bisection on the capsule's length,
exact to ``tol`` metres), for the crash pose and the report.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DRONE_RADIUS_M = 0.3
"""Default radius of the sphere that stands for the drone (a small camera drone)."""


def _rotation_z_to(direction: np.ndarray) -> np.ndarray:
    """A rotation matrix taking +z to the unit vector ``direction`` (fcl capsules lie along z)."""
    z = np.array([0.0, 0.0, 1.0])
    c = float(direction @ z)
    if c < -1 + 1e-12:
        return np.diag([1.0, -1.0, -1.0])
    axis = np.cross(z, direction)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + K + K @ K / (1 + c)


@dataclass
class Contact:
    """Where a step first touches the scene."""

    fraction: float
    """Fraction of the step's segment flown when the sphere first touches (0..1)."""
    center: np.ndarray
    """The sphere's centre at first touch (metres)."""


class SweptSphereCollider:
    """Exact sphere and swept-sphere (capsule) queries against one triangle mesh (python-fcl).

    The BVH is built once per scene (≈ 0.5 s for 180k triangles here; SIM-NOTES measured
    2–5 s for 211k on a busier machine), lazily on the first query."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, radius: float = DRONE_RADIUS_M):
        self.vertices = np.asarray(vertices, np.float64)
        self.faces = np.asarray(faces, np.int32)
        self.radius = float(radius)
        self._object = None
        self.queries = 0

    @property
    def mesh_object(self):
        if self._object is None:
            import fcl

            model = fcl.BVHModel()
            model.beginModel(len(self.vertices), len(self.faces))
            model.addSubModel(self.vertices, self.faces)
            model.endModel()
            self._object = fcl.CollisionObject(model, fcl.Transform())
        return self._object

    def _collide(self, geometry, R: np.ndarray, t: np.ndarray) -> bool:
        import fcl

        self.queries += 1
        obj = fcl.CollisionObject(geometry, fcl.Transform(R, t))
        return fcl.collide(obj, self.mesh_object, fcl.CollisionRequest(), fcl.CollisionResult()) > 0

    def sphere_hits(self, center, radius: float | None = None) -> bool:
        """Does a sphere at ``center`` overlap the mesh?"""
        import fcl

        r = self.radius if radius is None else float(radius)
        return self._collide(fcl.Sphere(r), np.eye(3), np.asarray(center, float))

    def segment_hits(self, a, b, radius: float | None = None) -> bool:
        """Does a sphere moving from ``a`` to ``b`` (straight) touch the mesh on the way?"""
        import fcl

        a, b = np.asarray(a, float), np.asarray(b, float)
        r = self.radius if radius is None else float(radius)
        d = b - a
        length = float(np.linalg.norm(d))
        if length < 1e-9:
            return self.sphere_hits(a, r)
        return self._collide(fcl.Capsule(r, length), _rotation_z_to(d / length), (a + b) / 2)

    def first_contact(self, a, b, radius: float | None = None, tol: float = 1e-3) -> Contact | None:
        """None when the step is free, else where along it the sphere first touches."""
        a, b = np.asarray(a, float), np.asarray(b, float)
        if not self.segment_hits(a, b, radius):
            return None
        if self.sphere_hits(a, radius):
            return Contact(0.0, a.copy())
        lo, hi = 0.0, 1.0  # free up to lo, touching by hi
        length = float(np.linalg.norm(b - a))
        while (hi - lo) * length > tol:
            mid = (lo + hi) / 2
            if self.segment_hits(a, a + mid * (b - a), radius):
                hi = mid
            else:
                lo = mid
        return Contact(hi, a + hi * (b - a))

    def distance(self, center) -> float:
        """Distance from a point to the mesh (for spawn clearance and tests; slower than a hit test)."""
        import fcl

        obj = fcl.CollisionObject(fcl.Sphere(1e-6), fcl.Transform(np.asarray(center, float)))
        result = fcl.DistanceResult()
        d = fcl.distance(obj, self.mesh_object, fcl.DistanceRequest(), result)
        return max(float(d), 0.0) + 1e-6 if d >= 0 else 0.0


class CombinedCollider(SweptSphereCollider):
    """A scene's collider plus a few more triangles (an obstacle placed for one start): a
    query hits when it hits either. The scene's BVH is reused as it is (rebuilding it with
    the obstacle in would cost 0.4–1.4 s per start); the obstacle's own BVH is tiny."""

    def __init__(self, base: SweptSphereCollider, vertices: np.ndarray, faces: np.ndarray):
        super().__init__(vertices, faces, base.radius)
        self.base = base

    def _collide(self, geometry, R: np.ndarray, t: np.ndarray) -> bool:
        return self.base._collide(geometry, R, t) or super()._collide(geometry, R, t)

    def distance(self, center) -> float:
        return min(self.base.distance(center), super().distance(center))
