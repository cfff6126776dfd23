"""Compiled inner loops of direct image alignment (numba): the points' warp and the Gauss-Newton system.

Profiled on room1 through H.264 (the walk at the last stop the same), the linearisation of ``align`` was
44 % of the engine's time: about 0.44 ms a call on 900 points, all numpy's per-call overhead (some 40
array operations on short arrays) and three ``cv2.remap`` calls. Here each is one loop over the points.
Sampling is exact bilinear interpolation (``cv2.remap`` rounds the position to 1/32 pixel). Compiled once
per machine (``cache=True``: numba's cache beside this file, or in memory where that is read-only);
``warm_up`` compiles at engine start instead of at the first frame.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def _bilinear(image, u, v):
    x0, y0 = int(np.floor(u)), int(np.floor(v))
    ax, ay = u - x0, v - y0
    top = (1.0 - ax) * image[y0, x0] + ax * image[y0, x0 + 1]
    bottom = (1.0 - ax) * image[y0 + 1, x0] + ax * image[y0 + 1, x0 + 1]
    return (1.0 - ay) * top + ay * bottom


@njit(cache=True)
def warp(T, xn, rho, image, gx, gy, fx, fy, cx, cy):
    """Each point seen from T: (q (n, 3), inside (n,) bool, intensity, d/dx, d/dy there (n,) each).

    ``q = R x_n + t rho`` (the point times its inverse depth); inside: in front and at least one pixel
    from the border; the three samples are 0 outside.
    """
    n = xn.shape[0]
    h, w = image.shape
    q = np.empty((n, 3))
    inside = np.zeros(n, np.bool_)
    warped, gxs, gys = np.zeros(n), np.zeros(n), np.zeros(n)
    for k in range(n):
        for i in range(3):
            q[k, i] = T[i, 0] * xn[k, 0] + T[i, 1] * xn[k, 1] + T[i, 2] * xn[k, 2] + T[i, 3] * rho[k]
        z = q[k, 2]
        if z <= 1e-6:
            continue
        u = fx * q[k, 0] / z + cx
        v = fy * q[k, 1] / z + cy
        if u < 1.0 or u > w - 2.0 or v < 1.0 or v > h - 2.0:
            continue
        inside[k] = True
        warped[k] = _bilinear(image, u, v)
        gxs[k] = _bilinear(gx, u, v)
        gys[k] = _bilinear(gy, u, v)
    return q, inside, warped, gxs, gys


@njit(cache=True)
def normal_equations(t, q, rho, s2, residual, gx, gy, fx, fy, sigma_grey, huber_grey):
    """(H (6, 6), g (6,), mean robust cost) of the points given (all inside), left perturbation (t, rotation).

    Per point: the pixel's derivative by the 3D point ``P = q / rho`` (``JP``), by the pose
    ``[JP, P x JP]``; weight Huber / (2 sigma^2 + (dr/drho)^2 sigma_rho^2), LSD-SLAM's variance.
    """
    H = np.zeros((6, 6))
    g = np.zeros(6)
    J = np.empty(6)
    cost = 0.0
    n = q.shape[0]
    for k in range(n):
        z = q[k, 2]
        iz = 1.0 / z
        px, py = q[k, 0] * iz, q[k, 1] * iz
        ru = rho[k] * iz
        gxf, gyf = gx[k] * fx, gy[k] * fy
        J[0] = gxf * ru
        J[1] = gyf * ru
        J[2] = -(gxf * px + gyf * py) * ru
        P0, P1, P2 = q[k, 0] / rho[k], q[k, 1] / rho[k], q[k, 2] / rho[k]
        J[3] = P1 * J[2] - P2 * J[1]
        J[4] = P2 * J[0] - P0 * J[2]
        J[5] = P0 * J[1] - P1 * J[0]
        dr_drho = (gxf * (t[0] * z - q[k, 0] * t[2]) + gyf * (t[1] * z - q[k, 1] * t[2])) * iz * iz
        var = 2.0 * sigma_grey * sigma_grey + dr_drho * dr_drho * s2[k]
        r = residual[k]
        absr = abs(r)
        if absr <= huber_grey:
            weight = 1.0 / var
            cost += 0.5 * r * r / var
        else:
            weight = huber_grey / absr / var
            cost += huber_grey * (absr - 0.5 * huber_grey) / var
        for i in range(6):
            wi = weight * J[i]
            g[i] += wi * r
            for j in range(i, 6):
                H[i, j] += wi * J[j]
    for i in range(6):
        for j in range(i):
            H[i, j] = H[j, i]
    return H, g, cost / max(n, 1)


def warm_up() -> None:
    """Compile (or load from numba's cache) both kernels on a tiny problem."""
    image = np.zeros((8, 8), np.float32)
    xn = np.array([[0.0, 0.0, 1.0]])
    one = np.ones(1)
    q, _, warped, gx, gy = warp(np.eye(4), xn, one, image, image, image, 2.0, 2.0, 4.0, 4.0)
    normal_equations(np.zeros(3), q, one, one, warped, gx, gy, 2.0, 2.0, 4.0, 9.0)
