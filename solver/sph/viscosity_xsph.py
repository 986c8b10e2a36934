"""XSPH artificial viscosity (Monaghan 1989; Schechter & Bridson 2012 form), coefficient k^v
(seed paper, NOTES III decision: k^v is the XSPH coefficient, 0.01 in all its tests).

Velocity filter written as an acceleration over one step dt:
    a_i = (k^v / dt) [ sum_j (2 m_j / (rho_i + rho_j)) (v_j - v_i) W_ij
                       + sum_b V_b (v_b - v_i) W_ib ],
with the symmetric density average so the fluid pair exchange conserves momentum exactly for
mixed masses (m_i a_i = -m_j a_j). The boundary sum (Akinci 2012 volumes V_b, boundary
velocities v_b) is the wall friction of Akinci et al. 2012 Sec. 4.2 written in the same XSPH
form: liquid drags along colliders and cloth (pore particles) toward their velocity, and a
puddle on a floor comes to rest instead of gliding on a frictionless boundary. Its reaction
m_i a_i goes to the boundary particle (momentum is exchanged, never created).
"""

from __future__ import annotations

import warp as wp

from .kernels import cubic_w

__all__ = ["xsph_term", "xsph_boundary_term"]


@wp.func
def xsph_term(vi: wp.vec3, vj: wp.vec3, mj: float, rho_i: float, rho_j: float, r: float, h: float):
    """(2 m_j / (rho_i + rho_j)) (v_j - v_i) W_ij [m/s] (multiply by k^v / dt)."""
    return (2.0 * mj / (rho_i + rho_j)) * cubic_w(r, h) * (vj - vi)


@wp.func
def xsph_boundary_term(vi: wp.vec3, vb: wp.vec3, Vb: float, r: float, h: float):
    """V_b (v_b - v_i) W_ib [m/s] (multiply by k^v / dt): wall friction."""
    return Vb * cubic_w(r, h) * (vb - vi)
