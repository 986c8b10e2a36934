"""Surface tension and adhesion of Akinci, Akinci & Teschner 2013, "Versatile surface tension
and adhesion for SPH fluids" (ACM TOG 32(6)).

* Surface normal: n_i = h sum_j (m_j / rho_j) grad W_ij   (h: support radius).
* Cohesion:  F_coh = -gamma m_i m_j C(|x_ij|) x_ij / |x_ij|, spline C(r).
* Curvature: F_curv = -gamma m_i (n_i - n_j).
* Symmetrised sum: F_st = sum_j K_ij (F_coh + F_curv), K_ij = 2 rho0 / (rho_i + rho_j).
* Adhesion to boundary particles: F_adh = -beta m_i Psi_b A(|x_ib|) x_ib / |x_ib|,
  Psi_b = rho0 V_b, spline A(r).

Mixed radii: every pair uses h_ij = (h_i + h_j) / 2.
"""

from __future__ import annotations

import math

import warp as wp

__all__ = ["cohesion_c", "adhesion_a"]

_PI = wp.constant(math.pi)


@wp.func
def cohesion_c(r: float, h: float):
    """Akinci 2013 cohesion spline C(r) [1/m^3] (support h)."""
    if r > h or r <= 0.0:
        return 0.0
    h3 = h * h * h
    k = 32.0 / (_PI * h3 * h3 * h3)
    a = (h - r) * (h - r) * (h - r) * r * r * r
    if 2.0 * r > h:
        return k * a
    return k * (2.0 * a - h3 * h3 / 64.0)


@wp.func
def adhesion_a(r: float, h: float):
    """Akinci 2013 adhesion spline A(r) (support h)."""
    if r > h or 2.0 * r <= h:
        return 0.0
    t = -4.0 * r * r / h + 6.0 * r - 2.0 * h
    if t <= 0.0:
        return 0.0
    return 0.007 / wp.pow(h, 3.25) * wp.pow(t, 0.25)
