"""Smooth rigid-body motion T_world_body(t) as B-splines with analytic velocity, acceleration and angular rate.

Representation, and why: positions are a quintic B-spline in the world frame; the orientation is a
quintic B-spline on the four components of a sign-continuous unit quaternion ``s(t)``, normalised on
evaluation, ``q = s / |s|``. Both are fitted by one *linear* least-squares problem on uniform knots (the
same machinery for both), which keeps the fit fast, deterministic and free of iterations, and the
derivatives stay closed-form: with ``s`` the unnormalised spline,

    omega_body = 2 vec(conj(s) * s') / |s|^2
    alpha_body = 2 vec(conj(s) * s'') / |s|^2 - omega_body * 2 (s . s') / |s|^2

(``*`` the Hamilton product; the normalisation's derivative drops out of the vector part exactly).
A cumulative B-spline on SO(3) would have a rotation-invariant parametrisation but needs a nonlinear
fit and a much heavier derivative chain; on the shared mocap files |s| stays within 0.2 % of 1 at
the samples (it departs only inside long drop-outs, where it merely re-times the bridged rotation),
so the normalisation distorts nothing measurable. Quintic (C4) rather than cubic (C2) so the
accelerometer signal (second derivative) is itself smooth, with no kinks at the knots; the fit and
the peaks are otherwise the same (measured). A change of world frame (``transformed``: affine on
position coefficients, quaternion left-multiplication on orientation ones) and of time origin
(``shifted``) are exact maps of the coefficients or knots: no refit.

The fit minimises ``|B c - y|^2 + lam * integral |d^3 s/dt^3|^2`` (a light, exact jerk penalty): where
the samples have gaps longer than a knot interval (motion-capture drop-outs; the TUM-VI rooms have
gaps up to 2.5 s) it bridges them with the least-jerk curve instead of letting the coefficients
there swing (or the problem go singular); it leaves a constant acceleration untouched and is
negligible on the motion the knots resolve.

Times are in seconds on the motion's own axis ``[t_start_s, t_end_s]``; evaluating outside raises.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.interpolate import BSpline

from arcoord.common.errors import TrajectoryError
from arcoord.common.geometry import make_transform, quat_wxyz_from_rotation, rotation_from_quat_wxyz
from arcoord.common.trajectory import read_tum

log = logging.getLogger(__name__)

# Knot spacing for fits to motion-capture data: coarse enough that mocap jitter does not turn into
# spiky accelerations (0.05-0.1 s gives 20-60 m/s^2 and 10-20 rad/s spikes on TUM-VI), fine enough to
# follow a hand (RMS residual 0.4-0.9 mm and 0.1-0.5 deg on TUM-VI, AR table and EuRoC; peaks then
# <= 10.5 m/s^2 and 3.9 rad/s). 0.3 s starts to cut real motion (residuals 2-6 mm, 0.3-1.2 deg).
DEFAULT_KNOT_SPACING_S = 0.15
SPLINE_DEGREE = 5
# Jerk-penalty weight, relative to the data misfit of a one-knot-interval wiggle (see fit_penalised_spline):
# at 0.15 s knots 20 keeps TUM-VI gap bridges below 3 m/s^2 and 2.1 rad/s and changes RMS residuals < 0.03 mm.
_PENALTY_WEIGHT = 20.0
# Slack allowed when evaluating at the very ends of the domain (float round-off of shifted stamps).
_DOMAIN_SLACK_S = 1e-9


def _quat_product_vec_conj(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Vector part of conj(a) * b for stacks of wxyz quaternions (N, 4) -> (N, 3)."""
    wa, va = a[:, :1], a[:, 1:]
    wb, vb = b[:, :1], b[:, 1:]
    return wa * vb - wb * va - np.cross(va, vb)


def _left_multiplication_matrix(q_wxyz: np.ndarray) -> np.ndarray:
    """4x4 matrix L with L @ s == q * s (Hamilton, wxyz)."""
    w, x, y, z = q_wxyz
    return np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])


def sign_continuous_quats(quats_wxyz: np.ndarray) -> np.ndarray:
    """Unit quaternions with signs flipped so consecutive ones have a non-negative dot product."""
    q = np.asarray(quats_wxyz, dtype=float)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    if len(q) < 2:
        return q
    flips = np.einsum("ij,ij->i", q[1:], q[:-1]) < 0
    signs = np.concatenate([[1.0], np.where(np.cumsum(flips) % 2 == 1, -1.0, 1.0)])
    return q * signs[:, None]


def uniform_knots(t_start_s: float, t_end_s: float, spacing_s: float, degree: int = SPLINE_DEGREE) -> np.ndarray:
    """Clamped knot vector with interior knots spaced as close to ``spacing_s`` as divides the span."""
    n_intervals = max(1, int(round((t_end_s - t_start_s) / spacing_s)))
    breaks = np.linspace(t_start_s, t_end_s, n_intervals + 1)
    return np.concatenate([np.full(degree, t_start_s), breaks, np.full(degree, t_end_s)])


def derivative_penalty(knots: np.ndarray, degree: int, order: int) -> sp.csc_matrix:
    """Matrix P with c^T P c == integral of (d^order/dt^order of the spline)^2 over the knot span (exact)."""
    n_coef = len(knots) - degree - 1
    D = sp.identity(n_coef, format="csr")
    t, k = np.asarray(knots, dtype=float), degree
    for _ in range(order):  # coefficients of the derivative: k (c[i+1] - c[i]) / (t[i+k+1] - t[i+1])
        n = D.shape[0]
        scale = k / (t[np.arange(1, n) + k] - t[1:n])
        D = (sp.diags([-scale, scale], [0, 1], shape=(n - 1, n)) @ D).tocsr()
        t, k = t[1:-1], k - 1
    breaks = np.unique(t)
    nodes, weights = np.polynomial.legendre.leggauss(k + 1)  # exact for products of two degree-k pieces
    half = np.diff(breaks)[:, None] / 2
    x = ((breaks[:-1, None] + breaks[1:, None]) / 2 + half * nodes).ravel()
    w = (half * weights).ravel()
    B = BSpline.design_matrix(np.clip(x, t[k], t[-k - 1]), t, k)
    return (D.T @ (B.T @ sp.diags(w) @ B) @ D).tocsc()


def fit_penalised_spline(t_s: np.ndarray, values: np.ndarray, knots: np.ndarray, degree: int) -> BSpline:
    """Least-squares B-spline through ``values`` (N, D) at ``t_s`` with a light jerk penalty.

    The penalty weight makes a wiggle of one knot interval's wavelength cost ``_PENALTY_WEIGHT``
    times its data misfit; motions the spline resolves (wavelengths >= 4 intervals) are damped
    4^6 times less, and a constant acceleration not at all.
    """
    B = BSpline.design_matrix(t_s, knots, degree).tocsc()
    span = knots[-1] - knots[0]
    spacing = span / (len(np.unique(knots)) - 1)
    lam = _PENALTY_WEIGHT * (len(t_s) / span) * spacing**6 / (2 * np.pi) ** 6
    A = (B.T @ B + lam * derivative_penalty(knots, degree, 3)).tocsc()
    coef = np.asarray(spla.spsolve(A, B.T @ values)).reshape(B.shape[1], -1)
    return BSpline(knots, coef, degree, extrapolate=False)


class BodyMotion:
    """A smooth T_world_body(t) with analytic derivatives, vectorised over arrays of times in seconds."""

    def __init__(self, position_spline: BSpline, quat_spline: BSpline, t_start_s: float, t_end_s: float):
        if not t_end_s > t_start_s:
            raise TrajectoryError(f"motion needs t_end_s > t_start_s, got [{t_start_s}, {t_end_s}]")
        for name, spline, dim in (("position", position_spline, 3), ("quaternion", quat_spline, 4)):
            if spline.c.ndim != 2 or spline.c.shape[1] != dim:
                raise TrajectoryError(f"{name} spline must have coefficients of shape (n, {dim})")
            lo, hi = spline.t[spline.k], spline.t[-spline.k - 1]
            if t_start_s < lo - _DOMAIN_SLACK_S or t_end_s > hi + _DOMAIN_SLACK_S:
                raise TrajectoryError(f"{name} spline covers [{lo}, {hi}], not [{t_start_s}, {t_end_s}]")
        self._pos = position_spline
        self._quat = quat_spline
        self._vel = position_spline.derivative(1)
        self._acc = position_spline.derivative(2)
        self._dquat = quat_spline.derivative(1)
        self._ddquat = quat_spline.derivative(2)
        self.t_start_s = float(t_start_s)
        self.t_end_s = float(t_end_s)

    # ----------------------------------------------------------------------------------------- build
    @classmethod
    def from_samples(
        cls,
        t_s: np.ndarray,
        positions_m: np.ndarray,
        quats_wxyz: np.ndarray,
        knot_spacing_s: float = DEFAULT_KNOT_SPACING_S,
    ) -> BodyMotion:
        """Least-squares fit to pose samples; the motion spans the first to the last stamp."""
        t = np.asarray(t_s, dtype=float).ravel()
        p = np.asarray(positions_m, dtype=float)
        q = np.asarray(quats_wxyz, dtype=float)
        if p.shape != (len(t), 3) or q.shape != (len(t), 4):
            raise TrajectoryError(f"need t (N,), positions (N, 3), quats (N, 4); got {t.shape}, {p.shape}, {q.shape}")
        if len(t) < 2:
            raise TrajectoryError(f"need at least 2 pose samples to fit a motion, got {len(t)}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
            raise TrajectoryError("pose samples contain NaN or infinite values")
        if np.any(np.diff(t) <= 0):
            raise TrajectoryError("pose sample stamps must be strictly increasing")
        if np.any(np.linalg.norm(q, axis=1) < 1e-6):
            raise TrajectoryError("pose samples contain a zero quaternion")
        if not knot_spacing_s > 0:
            raise TrajectoryError(f"knot spacing must be positive, got {knot_spacing_s}")
        knots = uniform_knots(t[0], t[-1], knot_spacing_s)
        gaps = np.diff(t)
        n_gaps = int(np.sum(gaps > knot_spacing_s))
        if n_gaps:
            log.info(
                "%d sample gaps longer than the knot spacing %.3f s (longest %.2f s): bridged smoothly",
                n_gaps,
                knot_spacing_s,
                gaps.max(),
            )
        pos = fit_penalised_spline(t, p, knots, SPLINE_DEGREE)
        quat = fit_penalised_spline(t, sign_continuous_quats(q), knots, SPLINE_DEGREE)
        return cls(pos, quat, t[0], t[-1])

    @classmethod
    def from_tum(
        cls,
        path: str | Path,
        start_s: float = 0.0,
        seconds: float | None = None,
        knot_spacing_s: float = DEFAULT_KNOT_SPACING_S,
    ) -> BodyMotion:
        """Fit a TUM file (``t tx ty tz qx qy qz qw`` = T_world_body) over a window; the motion's t = 0 is its start.

        The window is [start_s, start_s + seconds] on the file's clock measured from its first stamp
        (to the file's end when ``seconds`` is None). The fit uses the samples just outside the window
        too, so the motion covers the window exactly (``duration_s == seconds``) unless the file ends
        first.
        """
        if start_s < 0 or (seconds is not None and not seconds > 0):
            raise TrajectoryError(f"need start_s >= 0 and seconds > 0, got start_s={start_s}, seconds={seconds}")
        traj = read_tum(path)
        t = (traj.stamps_ns - traj.stamps_ns[0]) / 1e9 - start_s
        p, q = traj.positions_m, traj.quats_wxyz
        end = t[-1] if seconds is None else min(seconds, t[-1])
        first = max(int(np.searchsorted(t, 0.0, side="right")) - 1, 0)
        last = min(int(np.searchsorted(t, end, side="left")), len(t) - 1)
        if end <= 0 or last - first < 1:
            raise TrajectoryError(
                f"{path}: no poses in the window [{start_s}, {start_s + (seconds or np.inf)}] s "
                f"(file spans 0-{t[-1] + start_s:.2f} s)"
            )
        keep = slice(first, last + 1)
        motion = cls.from_samples(t[keep], p[keep], q[keep], knot_spacing_s=knot_spacing_s)
        return motion.restricted(max(0.0, motion.t_start_s), end)

    # ------------------------------------------------------------------------------------ evaluate
    @property
    def duration_s(self) -> float:
        return self.t_end_s - self.t_start_s

    def _times(self, t_s: np.ndarray) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        if t.ndim != 1:
            raise TrajectoryError(f"times must be a 1-D array, got shape {t.shape}")
        lo, hi = self.t_start_s - _DOMAIN_SLACK_S, self.t_end_s + _DOMAIN_SLACK_S
        if t.size and (t.min() < lo or t.max() > hi or not np.all(np.isfinite(t))):
            raise TrajectoryError(
                f"times [{t.min():.6f}, {t.max():.6f}] s fall outside the motion [{self.t_start_s:.6f}, "
                f"{self.t_end_s:.6f}] s"
            )
        return np.clip(t, self.t_start_s, self.t_end_s)

    def quats_wxyz(self, t_s: np.ndarray) -> np.ndarray:
        """Unit quaternions (N, 4) of R_world_body, sign-continuous along time (w may be negative)."""
        s = self._quat(self._times(t_s))
        return s / np.linalg.norm(s, axis=1, keepdims=True)

    def positions_m(self, t_s: np.ndarray) -> np.ndarray:
        """Body origin in the world (N, 3)."""
        return self._pos(self._times(t_s))

    def pose(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(R_world_body (N, 3, 3), p_world_body_m (N, 3)) at ``t_s``."""
        return rotation_from_quat_wxyz(self.quats_wxyz(t_s)).reshape(-1, 3, 3), self.positions_m(t_s)

    def transforms(self, t_s: np.ndarray) -> np.ndarray:
        """T_world_body (N, 4, 4) at ``t_s``."""
        return make_transform(*self.pose(t_s))

    def sample(self, t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(positions_m (N, 3), quats_wxyz (N, 4)) at ``t_s``: the plain arrays of a trajectory."""
        return self.positions_m(t_s), self.quats_wxyz(t_s)

    def velocity_m_s(self, t_s: np.ndarray) -> np.ndarray:
        """Velocity of the body origin in the world frame (N, 3)."""
        return self._vel(self._times(t_s))

    def acceleration_m_s2(self, t_s: np.ndarray) -> np.ndarray:
        """Kinematic acceleration of the body origin in the world frame (N, 3), gravity not included."""
        return self._acc(self._times(t_s))

    def angular_velocity_body_rad_s(self, t_s: np.ndarray) -> np.ndarray:
        """omega with dR_world_body/dt = R_world_body [omega]x, in the body frame (N, 3): what a gyro reads."""
        t = self._times(t_s)
        s, ds = self._quat(t), self._dquat(t)
        return 2.0 * _quat_product_vec_conj(s, ds) / np.einsum("ij,ij->i", s, s)[:, None]

    def angular_velocity_world_rad_s(self, t_s: np.ndarray) -> np.ndarray:
        """Angular velocity in the world frame (N, 3)."""
        R, _ = self.pose(t_s)
        return np.einsum("nij,nj->ni", R, self.angular_velocity_body_rad_s(t_s))

    def angular_acceleration_body_rad_s2(self, t_s: np.ndarray) -> np.ndarray:
        """Time derivative of ``angular_velocity_body_rad_s`` (N, 3)."""
        t = self._times(t_s)
        s, ds, dds = self._quat(t), self._dquat(t), self._ddquat(t)
        n2 = np.einsum("ij,ij->i", s, s)[:, None]
        omega = 2.0 * _quat_product_vec_conj(s, ds) / n2
        return 2.0 * _quat_product_vec_conj(s, dds) / n2 - omega * (2.0 * np.einsum("ij,ij->i", s, ds)[:, None] / n2)

    # ----------------------------------------------------------------------------------- transform
    def shifted(self, offset_s: float) -> BodyMotion:
        """The same motion happening ``offset_s`` later: new(t + offset_s) == old(t)."""
        pos = BSpline(self._pos.t + offset_s, self._pos.c, self._pos.k, extrapolate=False)
        quat = BSpline(self._quat.t + offset_s, self._quat.c, self._quat.k, extrapolate=False)
        return BodyMotion(pos, quat, self.t_start_s + offset_s, self.t_end_s + offset_s)

    def rebased(self) -> BodyMotion:
        """The same motion with its time axis starting at 0."""
        return self.shifted(-self.t_start_s)

    def restricted(self, t_start_s: float, t_end_s: float) -> BodyMotion:
        """The same motion on the sub-interval [t_start_s, t_end_s] (times unchanged)."""
        if t_start_s < self.t_start_s - _DOMAIN_SLACK_S or t_end_s > self.t_end_s + _DOMAIN_SLACK_S:
            raise TrajectoryError(
                f"window [{t_start_s}, {t_end_s}] s is not inside the motion [{self.t_start_s}, {self.t_end_s}] s"
            )
        return BodyMotion(self._pos, self._quat, max(t_start_s, self.t_start_s), min(t_end_s, self.t_end_s))

    def transformed(self, T_new_world: np.ndarray) -> BodyMotion:
        """The motion seen from another world frame: T_new_body(t) = T_new_world @ T_world_body(t)."""
        T = np.asarray(T_new_world, dtype=float)
        R, t = T[:3, :3], T[:3, 3]
        if T.shape != (4, 4) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise TrajectoryError("T_new_world must be a 4x4 rigid transform with a proper rotation")
        # B-spline bases sum to one, so an affine map of the coefficients is the same map of the curve.
        pos = BSpline(self._pos.t, self._pos.c @ R.T + t, self._pos.k, extrapolate=False)
        L = _left_multiplication_matrix(quat_wxyz_from_rotation(R))
        quat = BSpline(self._quat.t, self._quat.c @ L.T, self._quat.k, extrapolate=False)
        return BodyMotion(pos, quat, self.t_start_s, self.t_end_s)

    def __repr__(self) -> str:
        return f"BodyMotion([{self.t_start_s:.3f}, {self.t_end_s:.3f}] s, {len(self._pos.c)} coefficients)"


def peak_dynamics(motion: BodyMotion, rate_hz: float = 200.0) -> dict[str, float]:
    """Peak and 99th-percentile |acceleration| (m/s^2), |angular rate| (rad/s) and speed (m/s) on a grid."""
    t = np.linspace(motion.t_start_s, motion.t_end_s, max(2, int(motion.duration_s * rate_hz) + 1))
    a = np.linalg.norm(motion.acceleration_m_s2(t), axis=1)
    w = np.linalg.norm(motion.angular_velocity_body_rad_s(t), axis=1)
    v = np.linalg.norm(motion.velocity_m_s(t), axis=1)
    return {
        "accel_max_m_s2": float(a.max()),
        "accel_p99_m_s2": float(np.percentile(a, 99)),
        "gyro_max_rad_s": float(w.max()),
        "gyro_p99_rad_s": float(np.percentile(w, 99)),
        "speed_max_m_s": float(v.max()),
        "speed_mean_m_s": float(v.mean()),
    }


def level_camera_rotation(motion: BodyMotion, rate_hz: float = 50.0) -> np.ndarray:
    """A fixed R_body_cam whose camera (x right, y down, z forward) is level on average over the motion.

    Rule (deterministic): camera y = the mean gravity-down direction seen in the body frame; camera z =
    the mean, in the body frame, of the horizontal vector from the body to the path's centroid, made
    perpendicular to y: the camera looks inwards (at the table, across the room) as much as a fixed
    mount allows. If that mean is degenerate (under 5 % of the mean distance: the body spins about the
    vertical), z falls back to the body axis most horizontal on average, signed towards the centroid.
    Camera x = y cross z. With y the mean down direction and z perpendicular to it, the time-averaged
    sines of pitch and of roll are exactly zero.
    """
    t = np.linspace(motion.t_start_s, motion.t_end_s, max(2, int(motion.duration_s * rate_hz) + 1))
    R, p = motion.pose(t)
    down_body = -R[:, 2, :]  # R^T (0, 0, -1) at each sample
    mean_down = down_body.mean(axis=0)
    if np.linalg.norm(mean_down) < 0.2:
        raise TrajectoryError("the body tumbles: gravity has no consistent direction in the body frame")
    y = mean_down / np.linalg.norm(mean_down)
    to_centre = p.mean(axis=0) - p
    to_centre[:, 2] = 0.0
    inward = np.einsum("nji,nj->i", R, to_centre) / len(t)
    inward -= (inward @ y) * y
    if np.linalg.norm(inward) >= 0.05 * np.linalg.norm(to_centre, axis=1).mean() and np.linalg.norm(inward) > 0:
        z = inward / np.linalg.norm(inward)
    else:
        axis = int(np.argmin(np.abs(down_body).mean(axis=0)))  # smallest mean |cos| to gravity
        z = np.eye(3)[axis] - y[axis] * y
        z /= np.linalg.norm(z)
        if np.einsum("nij,j,ni->", R, z, to_centre) < 0:
            z = -z
    return np.column_stack([np.cross(y, z), y, z])
