"""SPH kernels: normalisation, gradient symmetry, non-negative Laplacian kernel."""

import os

import numpy as np
import pytest
import warp as wp

from wick.solver.sph.kernels import (cubic_grad_w, cubic_grad_w_np, cubic_w, cubic_w_np,
                                     viscosity_laplacian, viscosity_laplacian_np)

DEVICE = os.environ.get("WICK_TEST_DEVICE", "cpu")


@wp.kernel
def _eval(d: wp.array(dtype=wp.vec3), h: float, w: wp.array(dtype=float),
          g: wp.array(dtype=wp.vec3), lap: wp.array(dtype=float)):
    i = wp.tid()
    r = wp.length(d[i])
    w[i] = cubic_w(r, h)
    g[i] = cubic_grad_w(d[i], h)
    lap[i] = viscosity_laplacian(r, h)


def _lattice(h, n_per_h):
    dx = h / n_per_h
    k = np.arange(-n_per_h - 1, n_per_h + 2)
    pts = np.stack(np.meshgrid(k, k, k, indexing="ij"), -1).reshape(-1, 3) * dx
    return pts.astype(np.float32), dx


def _run(pts, h):
    d = wp.get_device(DEVICE)
    n = pts.shape[0]
    w = wp.zeros(n, dtype=float, device=d)
    g = wp.zeros(n, dtype=wp.vec3, device=d)
    lap = wp.zeros(n, dtype=float, device=d)
    wp.launch(_eval, dim=n, inputs=[wp.array(pts, dtype=wp.vec3, device=d), float(h)],
              outputs=[w, g, lap], device=d)
    return w.numpy().astype(np.float64), g.numpy().astype(np.float64), lap.numpy().astype(np.float64)


@pytest.mark.parametrize("h", [0.02, 0.04, 0.1, 1.0])
def test_cubic_integrates_to_one(h):
    pts, dx = _lattice(h, 24)
    w, g, lap = _run(pts, h)
    assert abs(w.sum() * dx ** 3 - 1.0) < 2e-3
    # Mueller 2003 viscosity Laplacian: >= 0 everywhere and integral 15 / h^2
    assert lap.min() >= 0.0
    assert abs(lap.sum() * dx ** 3 * h * h / 15.0 - 1.0) < 1e-2
    # warp == numpy reference
    r = np.linalg.norm(pts.astype(np.float64), axis=1)
    np.testing.assert_allclose(w, cubic_w_np(r, h), rtol=1e-4, atol=1e-5 / h ** 3)
    np.testing.assert_allclose(g, cubic_grad_w_np(pts, h), rtol=1e-4, atol=1e-4 / h ** 4)
    np.testing.assert_allclose(lap, viscosity_laplacian_np(r, h), rtol=1e-4, atol=1e-4 / h ** 5)


@pytest.mark.parametrize("h", [0.04, 0.5])
def test_gradient_antisymmetric_and_sums_to_zero(h):
    pts, dx = _lattice(h, 6)
    w, g, _ = _run(pts, h)
    _, g_neg, _ = _run(-pts, h)
    np.testing.assert_allclose(g, -g_neg, atol=1e-6 * np.abs(g).max())
    # symmetric lattice: sum of gradients vanishes, and gradients point inward (W decreasing)
    assert np.abs(g.sum(axis=0)).max() < 1e-6 * np.abs(g).sum()
    r = np.linalg.norm(pts.astype(np.float64), axis=1)
    inside = (r > 0) & (r < h)
    assert np.all((g[inside] * pts[inside]).sum(1) <= 0.0)
    # gradient is the derivative of W: finite difference along x
    e = 1e-3 * h
    x = np.array([[0.3 * h, 0.1 * h, -0.2 * h], [0.7 * h, 0.0, 0.2 * h]], np.float64)
    for p in x:
        fd = (cubic_w_np(np.linalg.norm(p + [e, 0, 0]), h) - cubic_w_np(np.linalg.norm(p - [e, 0, 0]), h)) / (2 * e)
        gx = cubic_grad_w_np(p[None], h)[0, 0]
        assert abs(fd - gx) < 1e-4 * abs(gx) + 1e-6 / h ** 4
