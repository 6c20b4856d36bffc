"""The Unscented Kalman Filter over a camera path, and the quality score built on it.

State (13-D, the paper's): ``[x y z  qw qx qy qz  vx vy vz  ωx ωy ωz]``, camera-to-world,
in *normalised* units (mean camera speed = 1 unit per 15-fps frame), one step per frame.
Motion model: constant velocity and constant angular velocity, ``p ← p + v``,
``q ← exp(ω) ⊗ q`` (ω in the world frame, as the SPEC's ``ω_t = log(q_{t+1} ⊗ q_t⁻¹)``).
Measurement: position and quaternion (7-D).

The quaternion lives in its 4-D embedding, made safe three ways: every propagated and
averaged quaternion is re-normalised; measurements are sign-flipped to the hemisphere of
the previous one (``q`` and ``−q`` are one rotation); and means and residuals align each
quaternion's sign with the reference before adding or subtracting (a weighted sum of
``q`` and ``−q`` would cancel).

Sigma points and weights are filterpy's ``MerweScaledSigmaPoints`` (α=0.1, β=2, κ=10).
``engine="filterpy"`` runs filterpy's ``UnscentedKalmanFilter.predict/update`` and its
``rts_smoother`` with the functions below; they call the model once per sigma point in
Python (27 per step, ≈0.4 s for a 10-s path). ``engine="fast"`` (default) runs the same
equations on whole sigma-point arrays; its update uses the closed form that the
unscented transform reduces to for a linear measurement (see the loop), and its RTS
pass reuses the forward pass's predictions (the smoother re-propagates exactly the
points the forward predict did).
Both give the same numbers (``tests/test_ukf.py``: to 1e-9; measured 1e-13).

Score (``score_path``): the RTS-smoothed path is the filter's estimate of where the
camera really was given smooth motion; the score is the largest distance, over frames,
between an original camera centre and its smoothed position, in normalised units (so
0.2 means a fifth of the clip's mean per-frame displacement). A reconstruction that
jumps or jitters even for a few frames moves far from any smooth path there.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from scipy.linalg.lapack import dposv, dpotrf

from poses.quaternion import normalise, qconj, qexp, qlog, qmul, sign_continuous

DIM_X, DIM_Z = 13, 7
Q_SLICE = slice(3, 7)


# -- the model, for one state (filterpy's per-point API) and for many (arrays) ----------
def fx_many(X: np.ndarray, dt: float) -> np.ndarray:
    Y = X.copy()
    Y[:, 0:3] += X[:, 7:10] * dt
    Y[:, Q_SLICE] = normalise(qmul(qexp(X[:, 10:13] * dt), X[:, Q_SLICE]))
    return Y


def fx(x: np.ndarray, dt: float) -> np.ndarray:
    return fx_many(x[None], dt)[0]


def hx(x: np.ndarray) -> np.ndarray:
    return x[:DIM_Z]


def mean_many(sigmas: np.ndarray, Wm: np.ndarray) -> np.ndarray:
    """Weighted mean of states or measurements; the quaternion part aligned to the first
    point's sign, then renormalised."""
    x = Wm @ sigmas
    q = sigmas[:, Q_SLICE]
    dots = q @ q[0]
    if dots.min() < 0:
        x[Q_SLICE] = Wm @ (q * np.where(dots < 0, -1.0, 1.0)[:, None])
    x[Q_SLICE] = normalise(x[Q_SLICE])
    return x


def residual_many(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rows of A minus b; each quaternion part first flipped to b's hemisphere. Works for
    states (13) and measurements (7): both hold the quaternion at 3:7."""
    D = A - b
    qa = A[..., Q_SLICE]
    dots = qa @ b[Q_SLICE]
    if dots.min() < 0:  # rare: sigma points are close together
        D[..., Q_SLICE] = qa * np.where(dots < 0, -1.0, 1.0)[..., None] - b[Q_SLICE]
    return D


def residual(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return residual_many(a[None], b)[0]


def state_mean(sigmas, Wm):
    return mean_many(np.asarray(sigmas), np.asarray(Wm))


def _transform(sigmas, Wm, Wc, noise_cov=None):
    """Mean, covariance and residuals of a sigma set. Quaternions are first aligned to the
    first point's hemisphere; the mean then lies in it too, so residuals are differences
    (the same numbers as ``mean_many`` then ``residual_many``)."""
    q = sigmas[:, Q_SLICE]
    dots = q @ q[0]
    if dots.min() < 0:
        sigmas = sigmas.copy()
        sigmas[:, Q_SLICE] *= np.where(dots < 0, -1.0, 1.0)[:, None]
    x = Wm @ sigmas
    x[Q_SLICE] = normalise(x[Q_SLICE])
    D = sigmas - x
    P = (D.T * Wc) @ D
    if noise_cov is not None:
        P = P + noise_cov
    return x, P, D


def robust_sqrt(M: np.ndarray) -> np.ndarray:
    """Upper Cholesky factor (filterpy's convention: rows are the offsets); the negative
    centre weight of α=0.1 can leave P a hair from positive definite, so clip eigenvalues
    when Cholesky refuses."""
    upper, info = dpotrf(M, lower=0, clean=1)
    if info == 0:
        return upper
    else:
        w, V = np.linalg.eigh(0.5 * (M + M.T))
        return (V * np.sqrt(np.clip(w, 1e-12, None))).T


class ArraySigmaPoints(MerweScaledSigmaPoints):
    """filterpy's Merwe points and weights; the points built in one array operation."""

    def sigma_points(self, x, P):
        n = self.n
        U = self.sqrt(self.alpha ** 2 * (n + self.kappa) * P)  # (λ + n) P
        sigmas = np.empty((2 * n + 1, n))
        sigmas[0] = x
        np.add(x, U, out=sigmas[1:n + 1])
        np.subtract(x, U, out=sigmas[n + 1:])
        return sigmas


def sigma_points(engine: str) -> MerweScaledSigmaPoints:
    cls = ArraySigmaPoints if engine == "fast" else MerweScaledSigmaPoints
    return cls(DIM_X, alpha=0.1, beta=2.0, kappa=10.0, sqrt_method=robust_sqrt)


# -- filtering a path -------------------------------------------------------------------
@dataclass(frozen=True)
class NoiseModel:
    """Standard deviations, in normalised units per frame (positions) and radians."""

    position: float = 0.05
    """Measurement noise of a camera centre."""
    rotation: float = 0.005
    """Measurement noise of each quaternion component (≈ 0.6° of rotation)."""
    acceleration: float = 0.08
    """Process noise: change of velocity per frame (white-noise acceleration). Chosen on
    the EuRoC / UZH-FPV windows (tests/test_ukf.py): all clean windows score ≤ 0.15."""
    angular_acceleration: float = 0.005
    """Process noise: change of angular velocity per frame."""


def make_filter(first_p, first_q, next_p, next_q, noise: NoiseModel, engine: str = "fast"):
    points = sigma_points(engine)
    if engine not in ("fast", "filterpy"):
        raise ValueError(f"unknown UKF engine {engine!r}; choose 'fast' or 'filterpy'")
    ukf = UnscentedKalmanFilter(DIM_X, DIM_Z, 1.0, hx, fx, points, x_mean_fn=state_mean,
                                z_mean_fn=state_mean, residual_x=residual, residual_z=residual)
    v0 = np.asarray(next_p) - first_p
    w0 = qlog(qmul(next_q, qconj(first_q)))
    ukf.x = np.concatenate([first_p, first_q, v0, w0]).astype(float)
    ukf.P = np.diag(np.r_[[noise.position ** 2] * 3, [noise.rotation ** 2] * 4,
                          [(2 * noise.position) ** 2] * 3, [(2 * noise.rotation) ** 2] * 3])
    ukf.R = np.diag(np.r_[[noise.position ** 2] * 3, [noise.rotation ** 2] * 4])
    # White-noise acceleration: a velocity change a per frame moves the position by a/2.
    a, b = noise.acceleration ** 2, noise.angular_acceleration ** 2
    Q = np.zeros((DIM_X, DIM_X))
    for pos, vel, var in ((slice(0, 3), slice(7, 10), a), (None, slice(10, 13), b)):
        idx = np.arange(vel.start, vel.stop)
        Q[idx, idx] = var
        if pos is not None:
            pidx = np.arange(pos.start, pos.stop)
            Q[pidx, pidx] = var / 4
            Q[pidx, idx] = Q[idx, pidx] = var / 2
    Q[3:7, 3:7] = np.eye(4) * b / 4
    ukf.Q = Q
    return ukf


def _right_divide(A: np.ndarray, S: np.ndarray) -> np.ndarray:
    """A S⁻¹ for a symmetric positive-definite S (one LAPACK call; inv() where it isn't)."""
    _, X, info = dposv(S, A.T)
    return X.T if info == 0 else A @ np.linalg.inv(S)


def _filter_and_smooth_arrays(ukf: UnscentedKalmanFilter, zs: np.ndarray, Xs, Ps) -> np.ndarray:
    """filterpy's ``predict``/``update`` then ``rts_smoother`` equations, step for step, on
    whole arrays. The smoother's step k propagates sigma points of the filtered (x_k, P_k)
    exactly as the forward predict into k+1 did, so the forward pass keeps that prior and
    cross-covariance and the backward pass is matrix algebra only (same numbers)."""
    points, Wm, Wc, Q, R = ukf.points_fn, ukf.Wm, ukf.Wc, ukf.Q, ukf.R
    n = len(zs)
    priors, gains = [None] * n, [None] * n
    x, P = ukf.x.copy(), ukf.P.copy()
    for k in range(1, n):
        sigmas = points.sigma_points(x, P)
        xb, Pb, Db = _transform(fx_many(sigmas, 1.0), Wm, Wc, Q)
        # sigma points are x ± U with |U| ≪ 1: their quaternions never leave x's hemisphere,
        # so their residual is a plain difference
        gains[k - 1] = _right_divide(((sigmas - x).T * Wc) @ Db, Pb)
        priors[k] = (xb, Pb)
        x, P = xb, Pb
        # filterpy's update redraws sigma points x ± U of the prior and passes them through
        # h, which selects (position, quaternion). The set is symmetric about x and the
        # weights sum to 1, so that unscented transform is exactly the linear one:
        # zp = x[:7], S = P[:7, :7] + R, Pxz = P[:, :7] (filterpy's numbers, to rounding).
        zp = x[:DIM_Z]
        S = P[:DIM_Z, :DIM_Z] + R
        K = _right_divide(P[:, :DIM_Z], S)
        x = x + K @ residual(zs[k], zp)
        P = P - K @ S @ K.T
        x[Q_SLICE] = normalise(x[Q_SLICE])
        Xs[k], Ps[k] = x, P
    xs, ps = Xs.copy(), Ps.copy()
    for k in reversed(range(n - 1)):
        xb, Pb = priors[k + 1]
        K = gains[k]
        xs[k] = xs[k] + K @ residual(xs[k + 1], xb)
        ps[k] = ps[k] + K @ (ps[k + 1] - Pb) @ K.T
    return xs


def smooth_path(positions: np.ndarray, quats: np.ndarray, noise: NoiseModel = NoiseModel(),
                engine: str = "fast") -> tuple[np.ndarray, np.ndarray]:
    """Filtered and RTS-smoothed states (N, 13) of a path of N ≥ 2 poses (positions,
    camera→world quaternions)."""
    positions = np.asarray(positions, float)
    quats = sign_continuous(normalise(np.asarray(quats, float)))
    ukf = make_filter(positions[0], quats[0], positions[1], quats[1], noise, engine)
    zs = np.concatenate([positions, quats], 1)
    n = len(zs)
    Xs, Ps = np.zeros((n, DIM_X)), np.zeros((n, DIM_X, DIM_X))
    Xs[0], Ps[0] = ukf.x, ukf.P  # the first state is the first measurement
    if engine == "fast":
        smoothed = _filter_and_smooth_arrays(ukf, zs, Xs, Ps)
    else:
        for k in range(1, n):
            ukf.predict()
            ukf.update(zs[k])
            ukf.x[Q_SLICE] = normalise(ukf.x[Q_SLICE])
            Xs[k], Ps[k] = ukf.x, ukf.P
        smoothed, _, _ = ukf.rts_smoother(Xs, Ps)
    smoothed[:, Q_SLICE] = normalise(smoothed[:, Q_SLICE])
    return Xs, smoothed


def score_path(positions: np.ndarray, quats: np.ndarray, noise: NoiseModel = NoiseModel(),
               engine: str = "fast") -> dict:
    """Distances of the original centres from the RTS-smoothed path (normalised units)."""
    _, smoothed = smooth_path(positions, quats, noise, engine)
    dist = np.linalg.norm(np.asarray(positions, float) - smoothed[:, :3], axis=1)
    q_orig = sign_continuous(normalise(np.asarray(quats, float)))
    rot = np.degrees(np.linalg.norm(qlog(qmul(q_orig, qconj(normalise(smoothed[:, Q_SLICE])))), axis=1))
    worst = int(np.argmax(dist))
    return {"score": float(dist[worst]), "worst_frame": worst, "mean_distance": float(dist.mean()),
            "rotation_deviation_deg": float(rot.max()), "distances": dist}
