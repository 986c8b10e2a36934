"""XSPH artificial viscosity (Monaghan 1989; Schechter & Bridson 2012 form), coefficient k^v
(seed paper, NOTES III decision: k^v is the XSPH coefficient, 0.01 in all its tests).

Velocity filter written as an acceleration over one step dt:
    a_i = (k^v / dt) sum_j (2 m_j / (rho_i + rho_j)) (v_j - v_i) W_ij,
with the symmetric density average so the pair exchange conserves momentum exactly for
mixed masses (m_i a_i = -m_j a_j).
"""

from __future__ import annotations

import warp as wp

from .kernels import cubic_w

__all__ = ["xsph_term"]


@wp.func
def xsph_term(vi: wp.vec3, vj: wp.vec3, mj: float, rho_i: float, rho_j: float, r: float, h: float):
    """(2 m_j / (rho_i + rho_j)) (v_j - v_i) W_ij [m/s] (multiply by k^v / dt)."""
    return (2.0 * mj / (rho_i + rho_j)) * cubic_w(r, h) * (vj - vi)
