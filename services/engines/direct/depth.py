"""A keyframe's points and their inverse depths: made, filtered over frames by epipolar search, carried over.

Pure numpy/OpenCV, on the depth level of the pyramid. Each point's inverse depth is a Gaussian
(``rho``, ``sigma2``) in the map's own scale. After every tracked frame, the points not yet converged are
searched along their epipolar line in the frame, over ``rho +- 2 sigma`` (LSD-SLAM's stereo): five
samples along the line in both images (the keyframe's brightness-corrected), the best of up to
``max_search_samples`` positions refined to sub-sample by a parabola. The match's inverse depth, with a
variance from the line's pixel-per-inverse-depth and the gradient along it, is fused by a Kalman update
or, too far from the estimate, counted as an outlier. A new keyframe takes over the old one's points
that it sees (inverse depth and variance transformed) and adds new high-gradient pixels where none
landed, at the local median inverse depth and a wide variance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from arcoord.engines.direct.photometric import (
    LevelPoints,
    gradients,
    level_intrinsics,
    level_points,
    sample,
    select_points,
)

OFFSETS = np.arange(-2, 3, dtype=np.float64)  # the five samples along the epipolar line


@dataclass
class Keyframe:
    """One keyframe: its pyramid, pose in the map frame and its points with inverse depths."""

    keyframe_id: int
    stamp_ns: int
    T_map_cam: np.ndarray
    levels: list[np.ndarray]  # float32 pyramid
    u: np.ndarray  # (N,) pixels on the depth level
    v: np.ndarray
    x_n: np.ndarray  # (N, 3) normalised rays, z = 1
    rho: np.ndarray  # (N,) inverse depth
    sigma2: np.ndarray  # (N,) its variance
    good: np.ndarray  # (N,) inlier observations fused
    bad: np.ndarray  # (N,) outlier observations
    point_ids: np.ndarray  # (N,) int64, stable while a point is carried from keyframe to keyframe
    grad_x: np.ndarray  # (N,) keyframe gradient at the point (depth level)
    grad_y: np.ndarray
    tracking: dict[int, LevelPoints] | None = None

    @property
    def alive(self) -> np.ndarray:
        return self.rho > 0

    def converged(self, ratio: float) -> np.ndarray:
        return self.alive & (np.sqrt(self.sigma2) < ratio * self.rho)


def rays(K: np.ndarray, depth_level: int, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    fx, fy, cx, cy = level_intrinsics(K, depth_level)
    return np.column_stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)])


def make_keyframe(keyframe_id: int, stamp_ns: int, T_map_cam: np.ndarray, levels: list[np.ndarray], K: np.ndarray,
                  u: np.ndarray, v: np.ndarray, rho: np.ndarray, sigma2: np.ndarray, good: np.ndarray,
                  point_ids: np.ndarray, settings) -> Keyframe:  # fmt: skip
    s = settings
    image = levels[s.depth_level]
    gx, gy = gradients(image)
    kf = Keyframe(
        keyframe_id, stamp_ns, T_map_cam, levels, u, v, rays(K, s.depth_level, u, v), rho.astype(float),
        sigma2.astype(float), good.astype(np.int32), np.zeros(len(u), np.int32), point_ids.astype(np.int64),
        sample(gx, u, v), sample(gy, u, v),
    )  # fmt: skip
    refresh_tracking(kf, settings)
    return kf


def refresh_tracking(kf: Keyframe, settings) -> None:
    """The per-level point sets ``align`` uses (after points died or depths moved much)."""
    s = settings
    kf.tracking = {
        level: level_points(kf.levels[level], kf.u, kf.v, s.depth_level, level, kf.alive,
                            s.points_per_level[level] if level < len(s.points_per_level) else s.points_per_level[-1])
        for level in range(s.finest_level, s.coarsest_level + 1)
    }  # fmt: skip


def first_keyframe(keyframe_id: int, stamp_ns: int, levels: list[np.ndarray], K: np.ndarray, settings,
                   next_point_id: int, inverse_depth: float | None = None) -> Keyframe:  # fmt: skip
    """A map's first keyframe: every point at the same inverse depth, widely uncertain."""
    s = settings
    u, v, _ = select_points(levels[s.depth_level], s.grid_px, s.min_gradient, s.max_points)
    rho0 = s.initial_inverse_depth if inverse_depth is None else inverse_depth
    rho = np.full(len(u), rho0)
    sigma2 = (rho * s.initial_sigma_ratio) ** 2
    ids = next_point_id + np.arange(len(u), dtype=np.int64)
    return make_keyframe(keyframe_id, stamp_ns, np.eye(4), levels, K, u, v, rho, sigma2, np.zeros(len(u)), ids, s)


def seeded_keyframe(keyframe_id: int, stamp_ns: int, levels: list[np.ndarray], K: np.ndarray, settings,
                    next_point_id: int, corners_px: np.ndarray, inverse_depths: np.ndarray) -> Keyframe:  # fmt: skip
    """A map's first keyframe with its points' inverse depths seeded from a two-view start's corners."""
    s = settings
    d = s.depth_level
    u, v, _ = select_points(levels[d], s.grid_px, s.min_gradient, s.max_points)
    h, w = levels[d].shape
    cu = (corners_px[:, 0] + 0.5) * 0.5**d - 0.5
    cv = (corners_px[:, 1] + 0.5) * 0.5**d - 0.5
    rho = _neighbourhood_median(cu, cv, inverse_depths, u, v, w, h, float(np.median(inverse_depths)),
                                cell_px=max(8, 80 >> d))  # fmt: skip
    sigma2 = (rho * s.seed_sigma_ratio) ** 2
    ids = next_point_id + np.arange(len(u), dtype=np.int64)
    return make_keyframe(keyframe_id, stamp_ns, np.eye(4), levels, K, u, v, rho, sigma2, np.zeros(len(u)), ids, s)


def next_keyframe(old: Keyframe, T_new_old: np.ndarray, keyframe_id: int, stamp_ns: int, levels: list[np.ndarray],
                  K: np.ndarray, settings, next_point_id: int) -> Keyframe:  # fmt: skip
    """A new keyframe at ``levels`` (pose ``T_new_old`` from the old one): old points carried over, new ones added."""
    s = settings
    d = s.depth_level
    fx, fy, cx, cy = level_intrinsics(K, d)
    h, w = levels[d].shape
    keep = old.alive & (np.sqrt(old.sigma2) < 0.5 * old.rho)
    R, t = T_new_old[:3, :3], T_new_old[:3, 3]
    q = old.x_n[keep] @ R.T + old.rho[keep, None] * t
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = fx * q[:, 0] / q[:, 2] + cx, fy * q[:, 1] / q[:, 2] + cy
        rho = old.rho[keep] / q[:, 2]
        # d rho_new / d rho = (r3 . x_n) / q_z^2
        sigma = (
            np.sqrt(old.sigma2[keep]) * np.abs(old.x_n[keep] @ R[2]) / q[:, 2] ** 2 + s.propagation_sigma_ratio * rho
        )
    border = 4
    inside = (q[:, 2] > 1e-6) & (rho > 0) & (u >= border) & (u < w - border) & (v >= border) & (v < h - border)
    u, v, rho, sigma = u[inside], v[inside], rho[inside], sigma[inside]
    good = old.good[keep][inside]
    ids = old.point_ids[keep][inside]
    # one point per grid cell: the most certain
    cell = (v // s.grid_px).astype(np.int64) * (w // s.grid_px + 1) + (u // s.grid_px).astype(np.int64)
    order = np.lexsort((sigma / rho, cell))
    first = np.unique(cell[order], return_index=True)[1]
    pick = order[first]
    u, v, rho, sigma, good, ids, cell = u[pick], v[pick], rho[pick], sigma[pick], good[pick], ids[pick], cell[pick]
    # new points where none landed, at the median inverse depth of their neighbourhood
    nu, nv, _ = select_points(levels[d], s.grid_px, s.min_gradient, s.max_points)
    ncell = (nv // s.grid_px).astype(np.int64) * (w // s.grid_px + 1) + (nu // s.grid_px).astype(np.int64)
    fresh = ~np.isin(ncell, cell)
    room = max(0, s.max_points - len(u))
    nu, nv = nu[fresh][:room], nv[fresh][:room]
    nrho = _neighbourhood_median(
        u, v, rho, nu, nv, w, h, float(np.median(rho)) if rho.size else s.initial_inverse_depth
    )
    nsigma = nrho * s.initial_sigma_ratio
    new_ids = next_point_id + np.arange(len(nu), dtype=np.int64)
    return make_keyframe(
        keyframe_id, stamp_ns, old.T_map_cam @ np.linalg.inv(T_new_old), levels, K,
        np.concatenate([u, nu]), np.concatenate([v, nv]), np.concatenate([rho, nrho]),
        np.concatenate([sigma, nsigma]) ** 2, np.concatenate([good, np.zeros(len(nu), np.int32)]),
        np.concatenate([ids, new_ids]), s,
    )  # fmt: skip


def _neighbourhood_median(u, v, rho, nu, nv, w, h, fallback: float, cell_px: int = 40) -> np.ndarray:
    """For each new pixel, the median inverse depth of the known points in its ``cell_px`` block (else ``fallback``)."""
    if nu.size == 0:
        return np.empty(0)
    cols = w // cell_px + 1
    known = (v // cell_px).astype(np.int64) * cols + (u // cell_px).astype(np.int64)
    medians = {}
    if rho.size:
        order = np.argsort(known)
        blocks, starts = np.unique(known[order], return_index=True)
        for block, part in zip(blocks.tolist(), np.split(rho[order], starts[1:])):
            medians[block] = float(np.median(part))
    wanted = (nv // cell_px).astype(np.int64) * cols + (nu // cell_px).astype(np.int64)
    return np.array([medians.get(b, fallback) for b in wanted.tolist()], float)


def update_depths(kf: Keyframe, levels_cur: list[np.ndarray], T_cur_kf: np.ndarray, affine: tuple[float, float],
                  K: np.ndarray, settings) -> tuple[int, int]:  # fmt: skip
    """One epipolar search and fusion for the points not yet converged; (fused, outliers)."""
    s = settings
    d = s.depth_level
    fx, fy, cx, cy = level_intrinsics(K, d)
    cur, ref = levels_cur[d], kf.levels[d]
    h, w = cur.shape
    idx = np.flatnonzero(kf.alive & ~kf.converged(s.converged_sigma_ratio))
    if idx.size == 0:
        return 0, 0
    R, t = T_cur_kf[:3, :3], T_cur_kf[:3, 3]
    xn, rho, sigma = kf.x_n[idx], kf.rho[idx], np.sqrt(kf.sigma2[idx])
    lo = np.maximum(rho - 2 * sigma, 0.25 * rho)  # not beyond 4x the depth: infinity is not searched
    hi = rho + 2 * sigma
    base = xn @ R.T  # q(rho) = base + t rho

    def project(r):
        q = base + r[..., None] * t
        with np.errstate(divide="ignore", invalid="ignore"):
            return fx * q[..., 0] / q[..., 2] + cx, fy * q[..., 1] / q[..., 2] + cy, q[..., 2]

    u_lo, v_lo, z_lo = project(lo)
    u_hi, v_hi, z_hi = project(hi)
    length = np.hypot(u_hi - u_lo, v_hi - v_lo)
    ok = (z_lo > 1e-6) & (z_hi > 1e-6) & np.isfinite(length) & (length >= s.min_search_px)
    # the line's direction in the keyframe: where a one-pixel step along it lands in the frame
    dir_cur = np.column_stack([u_hi - u_lo, v_hi - v_lo]) / np.maximum(length, 1e-9)[:, None]
    # keyframe direction: the epipole (the frame's centre seen from the keyframe) to the point
    centre_kf = -R.T @ t
    u_kf, v_kf = kf.u[idx], kf.v[idx]
    if abs(centre_kf[2]) > 1e-9:
        e = np.array([fx * centre_kf[0] / centre_kf[2] + cx, fy * centre_kf[1] / centre_kf[2] + cy])
        dir_kf = np.column_stack([u_kf - e[0], v_kf - e[1]]) * np.sign(centre_kf[2])
    else:
        dir_kf = np.tile([fx * centre_kf[0], fy * centre_kf[1]], (idx.size, 1))
    dir_kf /= np.maximum(np.linalg.norm(dir_kf, axis=1), 1e-9)[:, None]
    # orient it like the frame's line, and measure the step's length there (scale change)
    step_kf_n = np.column_stack([dir_kf[:, 0] / fx, dir_kf[:, 1] / fy, np.zeros(idx.size)])
    q_mid = base + rho[:, None] * t
    q_nb = q_mid + step_kf_n @ R.T
    with np.errstate(divide="ignore", invalid="ignore"):
        du = fx * q_nb[:, 0] / q_nb[:, 2] - fx * q_mid[:, 0] / q_mid[:, 2]
        dv = fy * q_nb[:, 1] / q_nb[:, 2] - fy * q_mid[:, 1] / q_mid[:, 2]
    along = du * dir_cur[:, 0] + dv * dir_cur[:, 1]
    flip = np.where(along < 0, -1.0, 1.0)
    dir_kf *= flip[:, None]
    step_cur = np.clip(np.abs(along), 0.5, 2.0)
    g_along = kf.grad_x[idx] * dir_kf[:, 0] + kf.grad_y[idx] * dir_kf[:, 1]
    ok &= np.abs(g_along) >= s.min_epipolar_gradient
    sel = np.flatnonzero(ok)
    if sel.size == 0:
        return 0, 0
    idx, rho, sigma, lo, hi, length = idx[sel], rho[sel], sigma[sel], lo[sel], hi[sel], length[sel]
    dir_cur, dir_kf, step_cur, g_along, base = dir_cur[sel], dir_kf[sel], step_cur[sel], g_along[sel], base[sel]
    u_kf, v_kf = u_kf[sel], v_kf[sel]
    n = idx.size
    m = int(np.clip(np.ceil(length.max()) + 1, 3, s.max_search_samples))
    fractions = np.linspace(0.0, 1.0, m)
    samples_rho = lo[:, None] + (hi - lo)[:, None] * fractions[None, :]  # (n, m)
    q = base[:, None, :] + samples_rho[..., None] * t
    with np.errstate(divide="ignore", invalid="ignore"):
        cu, cv = fx * q[..., 0] / q[..., 2] + cx, fy * q[..., 1] / q[..., 2] + cy
    pu = cu[..., None] + OFFSETS * (step_cur[:, None, None] * dir_cur[:, None, None, 0])
    pv = cv[..., None] + OFFSETS * (step_cur[:, None, None] * dir_cur[:, None, None, 1])
    inside = (pu >= 0) & (pu <= w - 1) & (pv >= 0) & (pv <= h - 1)
    values = sample(cur, pu.reshape(-1), pv.reshape(-1)).reshape(n, m, len(OFFSETS))
    ref_vals = sample(ref, (u_kf[:, None] + OFFSETS * dir_kf[:, :1]).reshape(-1),
                      (v_kf[:, None] + OFFSETS * dir_kf[:, 1:]).reshape(-1)).reshape(n, len(OFFSETS))  # fmt: skip
    ref_vals = np.exp(affine[0]) * ref_vals + affine[1]
    ssd = ((values - ref_vals[:, None, :]) ** 2).sum(axis=2)
    ssd[~inside.all(axis=2)] = np.inf
    best = np.argmin(ssd, axis=1)
    rows = np.arange(n)
    best_ssd = ssd[rows, best]
    # the second best away from the best's neighbours must be clearly worse (a unique match)
    masked = ssd.copy()
    for k in (-1, 0, 1):
        masked[rows, np.clip(best + k, 0, m - 1)] = np.inf
    second = masked.min(axis=1)
    matched = np.isfinite(best_ssd) & (best_ssd < len(OFFSETS) * s.match_ssd_grey**2) & (best_ssd < 0.7 * second)
    matched &= (best > 0) & (best < m - 1)
    b = np.clip(best, 1, m - 2)
    s0, s1, s2 = ssd[rows, b - 1], ssd[rows, b], ssd[rows, b + 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        offset = np.clip(0.5 * (s0 - s2) / (s0 - 2 * s1 + s2), -0.5, 0.5)
    offset = np.where(np.isfinite(offset), offset, 0.0)
    step_rho = (hi - lo) / (m - 1)
    rho_obs = samples_rho[rows, best] + offset * step_rho
    px_per_rho = length / np.maximum(hi - lo, 1e-12)
    sigma_px2 = s.pixel_sigma**2 + 2.0 * s.sigma_grey**2 / np.maximum(g_along**2, 1e-6)
    var_obs = sigma_px2 / px_per_rho**2
    var = sigma**2
    consistent = np.abs(rho_obs - rho) <= s.outlier_sigmas * np.sqrt(var + var_obs)
    fuse = matched & consistent
    new_rho = (var_obs * rho + var * rho_obs) / (var + var_obs)
    new_var = var * var_obs / (var + var_obs)
    fi = idx[fuse]
    kf.rho[fi], kf.sigma2[fi] = new_rho[fuse], new_var[fuse]
    kf.good[fi] += 1
    outlier = idx[~fuse & (matched | (best_ssd >= len(OFFSETS) * s.match_ssd_grey**2))]
    kf.bad[outlier] += 1
    dead = kf.bad > kf.good + s.max_outliers
    kf.rho[dead] = -1.0
    return int(fuse.sum()), int(outlier.size)
