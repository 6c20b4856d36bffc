"""SPEC conventions: relative poses, local motions, the horizontal flip."""
import numpy as np

from sim.paths import look_rotation
from poses.quaternion import from_matrix as rotmat_to_qvec
from poses.io import read_tum
from poses.path import flip_horizontal, integrate, motions, relative_to_first, resample
from tests.conftest import shared


def path_looking_at(centers, targets, up):
    quats = [rotmat_to_qvec(look_rotation(t - c, up)) for c, t in zip(centers, targets)]
    return np.asarray(centers, float), np.array(quats)


def test_round_trip_poses_motions_poses_on_a_real_trajectory():
    times, centers, quats = read_tum(shared("trajectories", "uzhfpv", "outdoor_forward_1_snapdragon_with_gt.txt"))
    _, c, q = resample(times, centers, quats, 15)
    c, q = c[300:450], q[300:450]
    positions, rel = relative_to_first(c, q)
    assert np.allclose(positions[0], 0) and np.allclose(rel[0], [1, 0, 0, 0])
    v, w = motions(positions, rel)
    back_p, back_q = integrate(positions[0], rel[0], v, w)
    np.testing.assert_allclose(back_p, positions, atol=1e-9)
    np.testing.assert_allclose(np.abs((back_q * rel).sum(1)), 1.0, atol=1e-9)
    # local motion does not depend on where the world frame is: rotate and move it
    from scipy.spatial.transform import Rotation
    R = Rotation.from_euler("zyx", [70, 20, -35], degrees=True)
    moved_c = R.apply(c) + np.array([3.0, -8.0, 1.5])
    moved_q = np.array([(R * Rotation.from_quat(x[[1, 2, 3, 0]])).as_quat()[[3, 0, 1, 2]] for x in q])
    v2, w2 = motions(*relative_to_first(moved_c, moved_q))
    np.testing.assert_allclose(v2, v, atol=1e-9)
    np.testing.assert_allclose(w2, w, atol=1e-9)
    assert np.linalg.norm(v, axis=1).mean() > 0.1  # a real flight, not a still camera


def test_horizontal_flip_equals_the_path_of_the_mirrored_scene():
    # A camera flies an arc to the left while looking at a tower, in a world placed at an
    # arbitrary pose. Mirror the *scene* left-right about the first camera's up-forward
    # plane and fly the mirrored arc looking at the mirrored tower: its normalised path and
    # motions must be the SPEC flip of the original's.
    s = np.linspace(0, 1.2, 40)
    local_centers = np.stack([-6 * (1 - np.cos(s)), 0.4 * s, 8 * np.sin(s)], 1)  # x right, y down, z fwd
    local_tower = np.array([-3.0, 1.0, 20.0])
    up = np.array([0.0, -1.0, 0.0])  # camera y points down
    mirror = np.diag([-1.0, 1.0, 1.0])
    # the first camera's frame inside the world
    from scipy.spatial.transform import Rotation
    R_w = Rotation.from_euler("zyx", [35, -10, 5], degrees=True).as_matrix()
    t_w = np.array([100.0, -40.0, 12.0])

    def world(points):
        return points @ R_w.T + t_w

    def fly(centers_local, tower_local):
        centers_w = world(centers_local)
        tower_w = world(tower_local[None])[0]
        up_w = R_w @ up
        return path_looking_at(centers_w, [tower_w] * len(centers_w), up_w)

    c1, q1 = fly(local_centers, local_tower)
    c2, q2 = fly(local_centers @ mirror, local_tower @ mirror)
    p1, r1 = relative_to_first(c1, q1)
    p2, r2 = relative_to_first(c2, q2)
    v1, w1 = motions(p1, r1)
    v2, w2 = motions(p2, r2)
    fp, fq, fv, fw = flip_horizontal(p1, r1, v1, w1)
    np.testing.assert_allclose(fp, p2, atol=1e-9)
    np.testing.assert_allclose(fq * np.sign((fq * r2).sum(1))[:, None], r2, atol=1e-9)
    np.testing.assert_allclose(fv, v2, atol=1e-9)
    np.testing.assert_allclose(fw, w2, atol=1e-9)
    assert np.abs(p1[:, 0]).max() > 1 and np.abs(w1[:, 1]).max() > 1e-3  # a real turn


def test_resample_takes_the_longest_run_and_an_exact_grid():
    t = np.r_[np.arange(0, 2, 0.05), np.arange(5, 9, 0.04)]
    c = np.stack([t, 2 * t, 0 * t], 1)
    q = np.tile([1.0, 0, 0, 0], (len(t), 1))
    ticks, cc, qq = resample(t, c, q, 15, max_gap_s=0.5)
    assert ticks[0] == 5 and np.allclose(np.diff(ticks), 1 / 15)
    np.testing.assert_allclose(cc[:, 1], 2 * ticks, atol=1e-9)
