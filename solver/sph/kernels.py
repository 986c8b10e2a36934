"""SPH smoothing kernels (3D), as Warp functions.

* Cubic spline with compact support h (the form of SPlisHSPlasH / Monaghan 1992 rescaled to
  support h): q = r / h, k = 8 / (pi h^3),
      W(q) = k (6 q^3 - 6 q^2 + 1)   for 0 <= q <= 1/2,
      W(q) = 2 k (1 - q)^3            for 1/2 < q <= 1,      0 otherwise;
  integral over R^3 = 1.
* Its gradient grad_i W(x_i - x_j) (antisymmetric in the pair).
* Mueller et al. 2003 viscosity-kernel Laplacian, lap W(r) = 45 / (pi h^6) (h - r) >= 0
  inside the support; integral over R^3 = 15 / h^2. Used by the porous absorption model
  (NOTES 2.5 decision: the cubic spline's Laplacian changes sign).

Mixed radii (Adams et al. 2007): particle support h_i = 4 r_i (`SUPPORT_PER_RADIUS`), pair
support h_ij = (h_i + h_j) / 2 (`pair_support`).
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

SUPPORT_PER_RADIUS = 4.0
"""h_i = SUPPORT_PER_RADIUS * r_i [-]."""

__all__ = ["SUPPORT_PER_RADIUS", "cubic_w", "cubic_grad_w", "cubic_w0", "pair_support",
           "viscosity_laplacian", "cubic_w_np", "cubic_grad_w_np", "viscosity_laplacian_np"]

_PI = wp.constant(math.pi)


@wp.func
def pair_support(hi: float, hj: float):
    """Symmetric pair support h_ij = (h_i + h_j) / 2 [m] (Adams et al. 2007)."""
    return 0.5 * (hi + hj)


@wp.func
def cubic_w(r: float, h: float):
    """Cubic spline W(r, h) [1/m^3]."""
    q = r / h
    k = 8.0 / (_PI * h * h * h)
    if q <= 0.5:
        q2 = q * q
        return k * (6.0 * q2 * q - 6.0 * q2 + 1.0)
    if q <= 1.0:
        a = 1.0 - q
        return k * 2.0 * a * a * a
    return 0.0


@wp.func
def cubic_w0(h: float):
    """W(0, h) [1/m^3]."""
    return 8.0 / (_PI * h * h * h)


@wp.func
def cubic_grad_w(d: wp.vec3, h: float):
    """grad W(d, h) with d = x_i - x_j [1/m^4] (zero at d = 0 and outside the support)."""
    r = wp.length(d)
    q = r / h
    if r <= 1.0e-9 * h or q > 1.0:
        return wp.vec3(0.0)
    l = 48.0 / (_PI * h * h * h)
    g = float(0.0)
    if q <= 0.5:
        g = l * q * (3.0 * q - 2.0)
    else:
        a = 1.0 - q
        g = -l * a * a
    return d * (g / (r * h))


@wp.func
def viscosity_laplacian(r: float, h: float):
    """Mueller 2003 viscosity kernel Laplacian 45 / (pi h^6) (h - r) >= 0 [1/m^5]."""
    if r >= h:
        return 0.0
    h3 = h * h * h
    return 45.0 / (_PI * h3 * h3) * (h - r)


# ---- numpy references (tests, host-side estimates) -----------------------------------
def cubic_w_np(r, h):
    r = np.asarray(r, np.float64)
    q = r / h
    k = 8.0 / (np.pi * h ** 3)
    return np.where(q <= 0.5, k * (6 * q ** 3 - 6 * q ** 2 + 1),
                    np.where(q <= 1.0, 2 * k * (1 - q) ** 3, 0.0))


def cubic_grad_w_np(d, h):
    d = np.asarray(d, np.float64)
    r = np.linalg.norm(d, axis=-1)
    q = r / h
    l = 48.0 / (np.pi * h ** 3)
    g = np.where(q <= 0.5, l * q * (3 * q - 2), np.where(q <= 1.0, -l * (1 - q) ** 2, 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(r > 1e-12, g / (r * h), 0.0)
    return d * s[..., None]


def viscosity_laplacian_np(r, h):
    r = np.asarray(r, np.float64)
    return np.where(r < h, 45.0 / (np.pi * h ** 6) * (h - r), 0.0)
