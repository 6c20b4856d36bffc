import numpy as np
from scipy.spatial.transform import Rotation

from poses.align import trajectory_error, umeyama
from poses.path import interpolate
from poses.quaternion import from_matrix as rotmat_to_qvec
from poses.quaternion import to_matrix as qvec_to_rotmat


def _path(n=50):
    t = np.linspace(0, 1, n)
    centers = np.stack([10 * t, 3 * np.sin(3 * t), 2 * t ** 2], 1)
    rots = Rotation.from_euler("zyx", np.stack([t, 0.3 * t, 0.1 * np.sin(5 * t)], 1)).as_matrix()
    return centers, rots


def test_umeyama_recovers_a_similarity():
    centers, _ = _path()
    R = Rotation.from_euler("xyz", [0.3, -1.0, 2.0]).as_matrix()
    s, R_est, t_est = umeyama(centers, 2.5 * (R @ centers.T).T + [1, 2, 3])
    assert np.isclose(s, 2.5) and np.allclose(R_est, R) and np.allclose(t_est, [1, 2, 3])


def test_trajectory_error_is_zero_up_to_similarity_and_sees_rotation_noise():
    centers, rots = _path()
    R = Rotation.from_euler("xyz", [0.1, 0.2, 0.3]).as_matrix()
    est_c = (0.1 * (R.T @ (centers - [5, 0, 0]).T)).T
    est_R = [R.T @ Rc for Rc in rots]
    err = trajectory_error(est_c, est_R, centers, rots)
    assert err["ate_pct"] < 1e-6 and err["rot_err_deg"] < 1e-4 and np.isclose(err["scale"], 10)
    # ±2° alternating per frame: no single alignment can absorb it
    noisy = [Rotation.from_rotvec([0, 0, np.radians(2) * (-1) ** i]).as_matrix() @ Re
             for i, Re in enumerate(est_R)]
    assert 1.9 < trajectory_error(est_c, noisy, centers, rots)["rot_err_deg"] < 2.1
    bent = est_c.copy()
    bent[25:] += [0.05, 0, 0]
    assert trajectory_error(bent, est_R, centers, rots)["ate_pct"] > 1


def test_rotation_error_is_defined_for_a_straight_line_path():
    # centres on a line leave the roll about it free; the orientation error must not care
    t = np.linspace(0, 1, 30)
    centers = np.stack([t, 0 * t, 0 * t], 1)
    rots = [Rotation.from_euler("z", 0.2 * x).as_matrix() for x in t]
    spin = Rotation.from_rotvec([1.0, 0, 0]).as_matrix()  # about the path axis
    est_c = centers.copy()
    est_R = [spin @ Rc for Rc in rots]
    assert trajectory_error(est_c, est_R, centers, rots)["rot_err_deg"] < 1e-4


def test_quaternion_round_trip_and_interpolation_midpoint():
    for q in [[1, 0, 0, 0], [0.5, 0.5, -0.5, 0.5], [0.1, 0.7, 0.2, -0.6]]:
        q = np.array(q) / np.linalg.norm(q)
        back = rotmat_to_qvec(qvec_to_rotmat(q))
        assert np.allclose(back, q * np.sign(q[0]))
    r0, r1 = np.eye(3), Rotation.from_rotvec([0, 0, 0.5]).as_matrix()
    c, q = interpolate([0, 1], [[0, 0, 0], [2, 0, 0]], rotmat_to_qvec(np.stack([r0, r1])), [0.5])
    assert np.allclose(c[0], [1, 0, 0])
    assert np.allclose(Rotation.from_matrix(qvec_to_rotmat(q[0])).as_rotvec(), [0, 0, 0.25])
