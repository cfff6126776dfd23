"""The compiled alignment loops against the same arithmetic in numpy (exact bilinear samples by scipy)."""

from __future__ import annotations

import numpy as np
from scipy.ndimage import map_coordinates

from arcoord.engines.direct import kernels
from arcoord.engines.direct.photometric import gradients


def reference(T, xn, rho, s2, Ikf, image, fx, fy, cx, cy, a, b, sigma_grey, huber_grey):
    """The Gauss-Newton system the numpy implementation built (photometric._linearise before the kernels)."""
    gx_img, gy_img = gradients(image)
    h, w = image.shape
    q = xn @ T[:3, :3].T + rho[:, None] * T[:3, 3]
    z = q[:, 2]
    u, v = fx * q[:, 0] / z + cx, fy * q[:, 1] / z + cy
    ok = (z > 1e-6) & (u >= 1.0) & (u <= w - 2.0) & (v >= 1.0) & (v <= h - 2.0)
    q, z, u, v, rho, s2, Ikf = q[ok], z[ok], u[ok], v[ok], rho[ok], s2[ok], Ikf[ok]

    def at(img):
        return map_coordinates(img.astype(np.float64), [v, u], order=1)

    r = at(image) - (np.exp(a) * Ikf + b)
    gx, gy = at(gx_img), at(gy_img)
    iz = 1.0 / z
    ru = rho * iz
    JP = np.column_stack([gx * fx * ru, gy * fy * ru, -(gx * fx * q[:, 0] + gy * fy * q[:, 1]) * iz * ru])
    J = np.hstack([JP, np.cross(q / rho[:, None], JP)])
    t = T[:3, 3]
    dr_drho = gx * fx * (t[0] * z - q[:, 0] * t[2]) * iz**2 + gy * fy * (t[1] * z - q[:, 1] * t[2]) * iz**2
    var = 2.0 * sigma_grey**2 + dr_drho**2 * s2
    absr = np.abs(r)
    weight = np.where(absr <= huber_grey, 1.0, huber_grey / absr) / var
    cost = np.mean(np.where(absr <= huber_grey, 0.5 * r**2, huber_grey * (absr - 0.5 * huber_grey)) / var)
    return ok, (J * weight[:, None]).T @ J, (J * weight[:, None]).T @ r, cost


def test_the_kernels_build_the_same_system_as_numpy():
    rng = np.random.default_rng(3)
    image = (rng.random((120, 160)) * 255).astype(np.float32)
    image = np.ascontiguousarray(np.cumsum(np.cumsum(image, 0), 1) % 251, np.float32)  # strong gradients
    gx_img, gy_img = gradients(image)
    n = 600
    xn = np.column_stack([rng.uniform(-0.7, 0.7, n), rng.uniform(-0.5, 0.5, n), np.ones(n)])
    rho = rng.uniform(0.2, 1.5, n)
    s2 = (rng.uniform(0.01, 0.3, n) * rho) ** 2
    Ikf = rng.uniform(10, 240, n).astype(np.float32)
    c, s = np.cos(0.03), np.sin(0.03)
    T = np.array([[c, 0, s, 0.05], [0, 1, 0, -0.02], [-s, 0, c, 0.01], [0, 0, 0, 1.0]])
    fx, fy, cx, cy = 100.0, 100.0, 79.5, 59.5
    a, b = 0.05, -3.0
    ok, H_ref, g_ref, cost_ref = reference(T, xn, rho, s2, Ikf, image, fx, fy, cx, cy, a, b, 4.0, 9.0)
    assert 100 < ok.sum() < n  # some points fall outside: the mask matters

    q, inside, warped, gx, gy = kernels.warp(T, xn, rho, image, gx_img, gy_img, fx, fy, cx, cy)
    np.testing.assert_array_equal(inside, ok)
    r = warped[inside] - (np.exp(a) * Ikf[inside] + b)
    H, g, cost = kernels.normal_equations(T[:3, 3].copy(), q[inside], rho[inside], s2[inside], r, gx[inside],
                                          gy[inside], fx, fy, 4.0, 9.0)  # fmt: skip
    np.testing.assert_allclose(H, H_ref, rtol=1e-6, atol=1e-9 * np.abs(H_ref).max())
    np.testing.assert_allclose(g, g_ref, rtol=1e-6, atol=1e-9 * np.abs(g_ref).max())
    assert abs(cost - cost_ref) < 1e-9 * cost_ref
    np.testing.assert_allclose(H, H.T)
