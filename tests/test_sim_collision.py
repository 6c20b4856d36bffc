"""The swept-sphere check against cases with analytic answers (sim/collision.py).

No false negatives, no false positives: every case is checked on both sides of its
contact distance, 5 cm in and 5 cm out, and the steps before the contact are free.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from sim.collision import SweptSphereCollider

R = 0.3
STEP_10MS = 10.0 / 15.0  # metres per 15-fps step at 10 m/s


def collider(*meshes, radius=R, rotation=None) -> SweptSphereCollider:
    mesh = trimesh.util.concatenate(meshes)
    V = np.asarray(mesh.vertices)
    if rotation is not None:
        V = V @ rotation.T
    return SweptSphereCollider(V, np.asarray(mesh.faces), radius)


def slab(x0: float, thickness: float, half: float = 10.0) -> trimesh.Trimesh:
    box = trimesh.creation.box((thickness, 2 * half, 2 * half))
    box.apply_translation([x0 + thickness / 2, 0, 0])
    return box


def rotation(axis, degrees) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    axis = np.asarray(axis, float)
    return Rotation.from_rotvec(np.radians(degrees) * axis / np.linalg.norm(axis)).as_matrix()


def test_wall_head_on_at_10_mps_hits_at_the_right_step():
    c = collider(slab(5.0, 0.2))
    first = math.ceil((5.0 - R) / STEP_10MS)  # the first step whose segment reaches x = 4.7
    for k in range(1, first):
        assert not c.segment_hits([(k - 1) * STEP_10MS, 0, 0], [k * STEP_10MS, 0, 0]), k
    a, b = np.array([(first - 1) * STEP_10MS, 0, 0]), np.array([first * STEP_10MS, 0, 0])
    contact = c.first_contact(a, b)
    assert contact is not None
    assert contact.center[0] == pytest.approx(5.0 - R, abs=2e-3)


@pytest.mark.parametrize("margin, hits", [(-0.05, True), (0.05, False)])
def test_wall_at_30_degrees(margin, hits):
    """A wall turned 30° about z; the sphere flies along +x and ends with a gap of
    ``margin`` to the wall (negative: that much overlap)."""
    turn = rotation([0, 0, 1], 30)
    wall = slab(0.0, 0.2)
    wall.apply_transform(np.r_[np.c_[turn, [6.0, 0, 0]], [[0, 0, 0, 1]]])
    c = collider(wall)
    normal = turn @ [1.0, 0, 0]  # the wall's near face: normal · (p − (6, 0, 0)) = 0
    # along +x the face is reached where normal · ((x, 0, 0) − (6, 0, 0)) = −R
    x_touch = 6.0 - R / normal[0]
    end = x_touch - margin / normal[0]
    assert c.segment_hits([x_touch - 1.0, 0, 0], [end, 0, 0]) is hits
    if hits:
        contact = c.first_contact([x_touch - 1.0, 0, 0], [end, 0, 0])
        assert contact.center[0] == pytest.approx(x_touch, abs=2e-3)


@pytest.mark.parametrize("margin, hits", [(-0.05, True), (0.05, False)])
def test_thin_pole_diagonal(margin, hits):
    """A 5-cm pole, and a path that climbs diagonally past it at a closest distance of
    r ± 5 cm; the whole scene turned 37° about a diagonal axis so nothing is axis-aligned.
    One long segment: the check covers the whole of it, not its ends."""
    h = 0.025
    pole = trimesh.creation.box((2 * h, 2 * h, 10.0))
    pole.apply_translation([0, 0, 5.0])
    turn = rotation([1, 1, 0.3], 37)
    c = collider(pole, rotation=turn)
    y0 = h + R + margin
    a, b = turn @ [-3.0, y0, 2.0], turn @ [3.0, y0, 5.0]
    assert c.segment_hits(a, b) is hits
    assert not c.sphere_hits(a) and not c.sphere_hits(b)  # the ends alone see nothing


def test_passing_5cm_beside_a_wire_is_free_and_grazing_it_is_not():
    """A horizontal 5-cm wire, crossed from above at 45°."""
    h = 0.025
    wire = trimesh.creation.box((20.0, 2 * h, 2 * h))
    wire.apply_translation([0, 0, 9.0])
    c = collider(wire)
    for margin, hits in ((0.05, False), (-0.05, True), (0.01, False), (-0.01, True)):
        above = 9.0 + h + R + margin  # closest height over the wire's top face
        a, b = [0.0, -2.0, above + 2.0], [0.0, 2.0, above - 2.0]
        # the path's lowest point over the wire (y = 0) is at z = above: closest = margin + R
        assert c.segment_hits(a, [0.0, 0.0, above]) is hits


def test_a_10_mps_step_through_a_02m_slab_is_a_hit():
    c = collider(slab(2.0, 0.2))
    a, b = np.array([2.0 - R - 0.01, 0, 0]), np.array([2.0 - R - 0.01 + STEP_10MS, 0, 0])
    assert c.segment_hits(a, b)
    # a small drone (5 cm) jumps clean over the slab: both ends are free, the step is not
    small = collider(slab(2.0, 0.2), radius=0.05)
    a, b = np.array([1.9, 0, 0]), np.array([1.9 + STEP_10MS, 0, 0])
    assert not small.sphere_hits(a) and not small.sphere_hits(b)
    assert small.segment_hits(a, b)
    assert small.first_contact(a, b).center[0] == pytest.approx(1.95, abs=2e-3)


def test_capsule_agrees_with_densely_sampled_spheres():
    """Random steps near a rock and a bumpy patch: the capsule hits whenever a sphere
    sampled every millimetre along the step does (no false negatives), and never unless
    a sphere 2 mm larger does (no false positives)."""
    rng = np.random.default_rng(0)
    rock = trimesh.creation.icosphere(subdivisions=1, radius=1.5)
    rock.vertices *= rng.uniform(0.8, 1.2, (len(rock.vertices), 1))
    g = np.linspace(-3, 3, 13)
    xx, yy = np.meshgrid(g, g)
    patch = trimesh.Trimesh(np.c_[xx.ravel(), yy.ravel(), 0.3 * np.sin(2 * xx.ravel()) - 1.5],
                            [[i * 13 + j, i * 13 + j + 1, (i + 1) * 13 + j + 1] for i in range(12) for j in range(12)]
                            + [[i * 13 + j, (i + 1) * 13 + j + 1, (i + 1) * 13 + j] for i in range(12) for j in range(12)])
    c = collider(rock, patch)
    agree = hits = 0
    for _ in range(120):
        a = rng.uniform(-2.5, 2.5, 3) * [1, 1, 0.8]
        d = rng.normal(size=3)
        b = a + STEP_10MS * d / np.linalg.norm(d)
        samples = np.linspace(0, 1, int(STEP_10MS / 0.001) + 1)
        dense = any(c.sphere_hits(a + s * (b - a)) for s in samples[::5]) or any(
            c.sphere_hits(a + s * (b - a)) for s in samples)
        capsule = c.segment_hits(a, b)
        if dense:
            assert capsule, (a, b)
        if capsule:
            assert any(c.sphere_hits(a + s * (b - a), R + 0.002) for s in samples), (a, b)
        agree += 1
        hits += capsule
    assert 10 < hits < 110  # both outcomes exercised
