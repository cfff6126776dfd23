"""Direct image alignment: a frame's SE3 pose and affine brightness against a keyframe's points with inverse depth.

Pure numpy/OpenCV, the linearisation's loops in ``kernels`` (numba). A point is a keyframe pixel (on the depth
level) with its normalised ray ``x_n`` (z = 1) and inverse depth ``rho``; seen from a frame with pose ``T_cur_kf``
it is at ``q = R x_n + t rho`` (the 3D point times ``rho``, which projects the same). The residual of a point is
``I_cur(pi(q)) - (exp(a) I_kf + b)`` with (a, b) the frame's brightness relative to the keyframe (an
exposure change or a dimmed light; re-estimated robustly at every iteration), weighted by Huber and by
its variance ``2 sigma_grey^2 + (dr/drho)^2 sigma_rho^2`` (LSD-SLAM's: a point of uncertain depth counts less where
its residual depends on the depth). Gauss-Newton runs from the coarsest pyramid level to the finest with
the current frame's gradients (forward compositional, left perturbation ``T <- exp(delta) T``); the
gyroscope's rotation is a prior on the rotation, the last frame's brightness a weak prior on (a, b).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from arcoord.engines.direct import kernels


def pyramid(gray: np.ndarray, levels: int) -> list[np.ndarray]:
    """Levels 0..levels-1 of the image as float32 (each a ``cv2.pyrDown`` of the one before)."""
    out = [gray]
    for _ in range(levels - 1):
        out.append(cv2.pyrDown(out[-1]))
    return [level.astype(np.float32) for level in out]


def gradients(image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(d/dx, d/dy) in grey levels per pixel (Scharr, normalised)."""
    return (
        cv2.Scharr(image, cv2.CV_32F, 1, 0, scale=1.0 / 32.0),
        cv2.Scharr(image, cv2.CV_32F, 0, 1, scale=1.0 / 32.0),
    )


def sample(image: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear values of ``image`` at pixels (u, v) (float32 arrays; outside: 0, mask it yourself)."""
    n = u.size
    if n == 0:
        return np.empty(0, np.float32)
    if n < 32000:  # remap's maps must have fewer than 32767 rows: longer lists are padded to rows of 1024
        map_u, map_v = u.astype(np.float32).reshape(-1, 1), v.astype(np.float32).reshape(-1, 1)
    else:
        rows = -(-n // 1024)
        map_u, map_v = np.zeros(rows * 1024, np.float32), np.zeros(rows * 1024, np.float32)
        map_u[:n], map_v[:n] = u.reshape(-1), v.reshape(-1)
        map_u, map_v = map_u.reshape(rows, 1024), map_v.reshape(rows, 1024)
    out = cv2.remap(image, map_u, map_v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
    return out.reshape(-1)[:n]


def level_intrinsics(K: np.ndarray, level: int) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) of pyramid level ``level`` (pyrDown halves about pixel centres)."""
    s = 0.5**level
    return K[0, 0] * s, K[1, 1] * s, (K[0, 2] + 0.5) * s - 0.5, (K[1, 2] + 0.5) * s - 0.5


def to_level(u: np.ndarray, from_level: int, to: int) -> np.ndarray:
    """Pixel coordinates on ``from_level`` as coordinates on level ``to``."""
    return (u + 0.5) * 2.0 ** (from_level - to) - 0.5


def select_points(image: np.ndarray, grid_px: int, min_gradient: float, max_points: int, border: int = 4):
    """High-gradient pixels, at most one per ``grid_px`` cell (its strongest), strongest first: (u, v, |g|)."""
    gx, gy = gradients(image)
    mag = np.hypot(gx, gy)
    mag[:border], mag[-border:], mag[:, :border], mag[:, -border:] = 0, 0, 0, 0
    h, w = mag.shape
    ch, cw = h // grid_px, w // grid_px
    cells = mag[: ch * grid_px, : cw * grid_px].reshape(ch, grid_px, cw, grid_px).transpose(0, 2, 1, 3)
    cells = cells.reshape(ch, cw, grid_px * grid_px)
    best = cells.argmax(axis=2)
    strength = np.take_along_axis(cells, best[..., None], axis=2)[..., 0]
    row, col = np.nonzero(strength > min_gradient)
    k = best[row, col]
    v = row * grid_px + k // grid_px
    u = col * grid_px + k % grid_px
    s = strength[row, col]
    order = np.argsort(-s)[:max_points]
    return u[order].astype(np.float64), v[order].astype(np.float64), s[order]


@dataclass
class LevelPoints:
    """A keyframe's points as tracked on one level: which points, their keyframe intensities."""

    index: np.ndarray  # into the keyframe's points
    u: np.ndarray  # keyframe pixel on this level
    v: np.ndarray
    intensity: np.ndarray  # I_kf there


def level_points(image: np.ndarray, u_depth: np.ndarray, v_depth: np.ndarray, depth_level: int, level: int,
                 usable: np.ndarray, max_points: int) -> LevelPoints:  # fmt: skip
    """The usable points on ``level``: on coarser levels, one per pixel there (then evenly thinned)."""
    index = np.flatnonzero(usable)
    u, v = to_level(u_depth[index], depth_level, level), to_level(v_depth[index], depth_level, level)
    if level > depth_level and index.size:
        cell = np.round(v).astype(np.int64) * image.shape[1] + np.round(u).astype(np.int64)
        _, first = np.unique(cell, return_index=True)
        index, u, v = index[first], u[first], v[first]
    if index.size > max_points:
        keep = np.linspace(0, index.size - 1, max_points).astype(np.int64)
        index, u, v = index[keep], u[keep], v[keep]
    return LevelPoints(index, u, v, sample(image, u, v))


@dataclass
class Alignment:
    """The result of ``align``: the pose and brightness, and how well the points agreed on the finest level."""

    T_cur_kf: np.ndarray
    affine: tuple[float, float]  # (a, b): I_cur ~ exp(a) I_kf + b
    visible: int  # points projected inside the frame
    inliers: int  # of those, |residual| below the Huber threshold
    residual_grey: float  # mean |residual| of the inliers
    points: int  # points tried on the finest level
    iterations: int


def steering_variance(rho: np.ndarray, sigma2: np.ndarray, max_sigma_ratio: float, min_points: int) -> np.ndarray:
    """The inverse-depth variances ``align`` weighs points by, with the unsure ones (sigma / rho above
    ``max_sigma_ratio``) made too uncertain to steer the pose, if at least ``min_points`` sure ones remain.

    A translation fitted to noisy inverse depths has the wrong length even with variance weights (errors
    in the variables), the depths filtered from that pose inherit it, and the loop drifts the map's
    scale: on the walk without IMU corrections 0.97 -> 0.70 in 30 s; with the unsure points left out of
    the pose 1.02 -> 0.99-1.05. Those points still get their depth filtered.
    """
    if max_sigma_ratio <= 0:
        return sigma2
    unsure = np.sqrt(sigma2) > max_sigma_ratio * rho
    if np.count_nonzero(~unsure) < min_points:
        return sigma2
    return np.where(unsure, 1e6 * (1.0 + rho**2), sigma2)


def align(
    levels_cur: list[np.ndarray],
    keyframe_levels: dict[int, LevelPoints],
    x_n: np.ndarray,
    rho: np.ndarray,
    sigma2: np.ndarray,
    K: np.ndarray,
    T_cur_kf: np.ndarray,
    affine: tuple[float, float],
    R_prior_cur_kf: np.ndarray | None,
    settings,
    t_prior_cur_kf: np.ndarray | None = None,
) -> Alignment:
    """Coarse-to-fine Gauss-Newton of ``T_cur_kf`` and (a, b) from the given start; see the module docstring."""
    s = settings
    T = np.array(T_cur_kf, float)
    a, b = float(affine[0]), float(affine[1])
    prior_rot = 1.0 / np.deg2rad(s.gyro_prior_sigma_deg) ** 2
    prior_trans = 1.0 / s.imu_translation_sigma_m**2 if s.imu_translation_sigma_m > 0 else 0.0
    total_iterations = 0
    stats = (0, 0, 0.0, 0)  # (visible, inliers, residual, points) on the finest level, by _agreement
    for level in range(s.coarsest_level, s.finest_level - 1, -1):
        pts = keyframe_levels.get(level)
        if pts is None or pts.index.size < 8:
            continue
        image = levels_cur[level]
        gx_img, gy_img = gradients(image)
        fx, fy, cx, cy = level_intrinsics(K, level)
        xn, r_i, s2, Ikf = x_n[pts.index], rho[pts.index], sigma2[pts.index], pts.intensity
        last_cost, last = np.inf, (T, a, b)
        for _ in range(s.iterations[level] if level < len(s.iterations) else s.iterations[-1]):
            total_iterations += 1
            terms = _linearise(T, a, b, xn, r_i, s2, Ikf, image, gx_img, gy_img, fx, fy, cx, cy, s)
            if terms is None:
                T, a, b = last
                break
            H, g, cost, (a_new, b_new) = terms
            if cost > last_cost:  # the last step made it worse: undo it, this level is done
                T, a, b = last
                break
            last_cost, last = cost, (T, a, b)
            a, b = a_new, b_new
            # priors: rotation toward the gyroscope's, brightness toward the last frame's
            if R_prior_cur_kf is not None:
                phi = cv2.Rodrigues(T[:3, :3] @ R_prior_cur_kf.T)[0].reshape(3)
                H[3:6, 3:6] += np.eye(3) * prior_rot
                g[3:6] += prior_rot * phi
            if t_prior_cur_kf is not None and prior_trans > 0.0:
                H[0:3, 0:3] += np.eye(3) * prior_trans
                g[0:3] += prior_trans * (T[:3, 3] - t_prior_cur_kf)
            ok, delta = cv2.solve(H + np.eye(6) * 1e-9 * np.trace(H), -g.reshape(6, 1), flags=cv2.DECOMP_CHOLESKY)
            if not ok:
                break
            delta = delta.reshape(6)
            T = _left_update(T, delta)
            if np.linalg.norm(delta[:3]) < s.converged_step and np.linalg.norm(delta[3:6]) < s.converged_step:
                break
    # the finest level's agreement at the final estimate
    final = keyframe_levels.get(s.finest_level)
    if final is not None and final.index.size:
        image = levels_cur[s.finest_level]
        fx, fy, cx, cy = level_intrinsics(K, s.finest_level)
        # judged on the points of known depth (a new keyframe's fresh points disagree until filtered), or on all
        # of them where they agree better (a young keyframe's few known points can be the worst of it)
        known = np.sqrt(sigma2[final.index]) < s.judge_sigma_ratio * rho[final.index]
        r = _residuals(T, a, b, x_n[final.index], rho[final.index], final.intensity, image, fx, fy, cx, cy)
        stats = every = _agreement(r, s.huber_grey)
        if np.count_nonzero(known) >= 50:
            stats = _agreement(r[known], s.huber_grey)
            if every[1] * max(stats[0], 1) > stats[1] * max(every[0], 1):
                stats = every
    visible, inliers, residual, points = stats
    return Alignment(T, (a, b), visible, inliers, residual, points, total_iterations)


def _project(T, xn, rho, fx, fy, cx, cy):
    q = xn @ T[:3, :3].T + rho[:, None] * T[:3, 3]
    z = q[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = fx * q[:, 0] / z + cx
        v = fy * q[:, 1] / z + cy
    return q, z, u, v


def _linearise(T, a, b, xn, rho, s2, Ikf, image, gx_img, gy_img, fx, fy, cx, cy, s):
    """(H, g, mean robust cost, (a, b)) at T, or None with fewer than 8 points inside (``kernels`` do the loops)."""
    q, inside, warped, gx, gy = kernels.warp(T, xn, rho, image, gx_img, gy_img, fx, fy, cx, cy)
    if np.count_nonzero(inside) < 8:
        return None
    q, rho, s2, Ikf = q[inside], rho[inside], s2[inside], Ikf[inside]
    warped, gx, gy = warped[inside], gx[inside], gy[inside]
    a, b = _brightness(warped, Ikf, a, b, s)
    r = warped - (np.exp(a) * Ikf + b)
    t = np.ascontiguousarray(T[:3, 3], dtype=np.float64)
    H, g, cost = kernels.normal_equations(t, q, rho, s2, r, gx, gy, fx, fy, s.sigma_grey, s.huber_grey)
    return H, g, cost, (a, b)


def _brightness(warped: np.ndarray, Ikf: np.ndarray, a: float, b: float, s) -> tuple[float, float]:
    """(a, b) of ``warped ~ exp(a) Ikf + b``, robustly: the median ratio, then the median offset.

    Medians, not least squares: a blurred frame has less contrast at the points' edges, which least
    squares would follow with a falling gain until the image looked flat; the median ratio stays.
    Points near their brightness model (|r| < 4 Huber thresholds) vote, starting from the given (a, b).
    """
    near = np.abs(warped - (np.exp(a) * Ikf + b)) < 4.0 * s.huber_grey
    near &= Ikf > 8.0
    if np.count_nonzero(near) < 16:
        return a, b
    a_new = float(np.clip(np.log(np.median(warped[near] / Ikf[near])), -s.max_log_gain, s.max_log_gain))
    b_new = float(np.clip(np.median(warped[near] - np.exp(a_new) * Ikf[near]), -s.max_offset_grey, s.max_offset_grey))
    return a_new, b_new


def _residuals(T, a, b, xn, rho, Ikf, image, fx, fy, cx, cy) -> np.ndarray:
    """|photometric residual| of each point at ``T`` (grey levels; NaN where it falls outside the image)."""
    h, w = image.shape
    _, z, u, v = _project(T, xn, rho, fx, fy, cx, cy)
    ok = (z > 1e-6) & (u >= 1.0) & (u <= w - 2.0) & (v >= 1.0) & (v <= h - 2.0)
    r = np.full(len(xn), np.nan)
    r[ok] = np.abs(sample(image, u[ok], v[ok]) - (np.exp(a) * Ikf[ok] + b))
    return r


def _agreement(r: np.ndarray, huber: float) -> tuple[int, int, float, int]:
    """(visible, inliers, their mean residual, points) of per-point residuals ``r`` (NaN: not visible)."""
    seen = np.isfinite(r)
    inl = r < huber  # (False where NaN)
    return int(np.count_nonzero(seen)), int(np.count_nonzero(inl)), float(r[inl].mean()) if inl.any() else 0.0, len(r)


def _left_update(T: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """exp(delta) T for delta = (translation, rotation) (first order in the translation's coupling)."""
    R_d = cv2.Rodrigues(np.ascontiguousarray(delta[3:6], dtype=np.float64))[0]
    out = np.eye(4)
    out[:3, :3] = R_d @ T[:3, :3]
    out[:3, 3] = R_d @ T[:3, 3] + delta[:3]
    return out
