"""Boundary handling of Akinci et al. 2012, "Versatile rigid-fluid coupling for incompressible
SPH" (ACM TOG 31(4)).

Collider surfaces (and the coupler's pore particles) are sampled with boundary particles b.
Each gets the volume (Akinci 2012, Sec. 3.1; gamma = 1, see BOUNDARY_GAMMA)

    V_b = gamma / sum_k W(x_b - x_k, h0),

summed over all boundary particles k within the support h0 = 4 r0, including b itself; the
fluid sees b with the rest-density-scaled volume Psi_b = rho0 V_b, which compensates
for uneven sampling. wick sums over the boundary particles of *all* colliders and cloths
together, so overlapping surfaces (a cloth lying on a floor) do not double the boundary
density. Volumes are recomputed on the device whenever the boundary moves or deforms.

Sampling matters as much as the volumes: collider surfaces are sampled on edge-aligned
lattices of spacing <= 2 r0 (`wick.io.sampling.sample_surface_lattice`); a barycentric
subdivision sized by triangle area leaves gaps of several spacings along the long side of
thin triangles (a 0.4 x 0.05 m box face got 2.7 cm between rows at r0 = 5 mm) and liquid
falls through them.
"""

from __future__ import annotations

import warp as wp
from ..build_options import module_options

from ..neighbors import GridView, grid_cell, grid_hash
from .kernels import cubic_w

wp.set_module_options(module_options("sph"))  # forward-only kernels; fast math per WICK_FAST_MATH

__all__ = ["compute_boundary_volume", "copy_pore_particles", "BOUNDARY_GAMMA"]

BOUNDARY_GAMMA = 1.0
"""Akinci 2012 volume scale gamma [-]: 1, as in the paper and SPlisHSPlasH's
`BoundaryModel_Akinci2012::computeBoundaryVolume` (V_b = 1 / sum_k W_bk). Measured on a
boundary sampled at 2 r0 (kernel support 4 r0): a half-space fluid lattice has rest
density at 1.1 x 2 r0 from the wall, a monolayer at 0.9 x 2 r0 and a lone particle at
0.5 x 2 r0 = r0, so liquid of any thickness is held off the surface by its pressure. With
gamma = 0.7 (tried: the bulk then rests at exactly 2 r0) a lone particle or a thinning
puddle never reaches rest density above the wall; it sinks into the boundary layer, where
the Akinci gradient vanishes, and glides on the advection clamp."""


@wp.kernel
def compute_boundary_volume(
    bx: wp.array(dtype=wp.vec3),
    n_boundary: int,
    grid: GridView,
    h: float,
    gamma: float,
    n_source: int,
    volume: wp.array(dtype=wp.float32),
):
    """V_b = gamma / sum_k W_bk (Akinci 2012) [m^3] for b < n_boundary, the sum over the
    boundary particles k < n_source of the grid (n_source = the collider particles: each
    boundary model's volumes come from its own particles, as SPlisHSPlasH computes them per
    boundary model; the pore particles have their own, the coupler's)."""
    b = wp.tid()
    if b >= n_boundary:
        return
    xb = bx[b]
    c = grid_cell(xb, grid.inv_cell_size)
    delta = float(0.0)
    R = grid.reach  # (cells walked on each side: 1, or 2 for a grid of half-support cells)
    for dz in range(-R, R + 1):
        for dy in range(-R, R + 1):
            for dx in range(-R, R + 1):
                cc = wp.vec3i(c[0] + dx, c[1] + dy, c[2] + dz)
                hb = grid_hash(cc, grid.mask)
                for s in range(grid.cell_start[hb], grid.cell_end[hb]):
                    k = grid.sorted_index[s]
                    if k >= n_source:
                        continue
                    xk = bx[k]
                    ck = grid_cell(xk, grid.inv_cell_size)
                    if ck[0] != cc[0] or ck[1] != cc[1] or ck[2] != cc[2]:
                        continue
                    delta += cubic_w(wp.length(xb - xk), h)
    if delta > 0.0:
        volume[b] = gamma / delta
    else:
        volume[b] = 0.0


@wp.kernel
def copy_pore_particles(
    pore_x: wp.array(dtype=wp.vec3),
    pore_v: wp.array(dtype=wp.vec3),
    offset: int,
    bvol: wp.array(dtype=wp.float32),
    bx: wp.array(dtype=wp.vec3),
    bv: wp.array(dtype=wp.vec3),
    bxv: wp.array(dtype=wp.vec4),
):
    """Pore particles p -> boundary slots offset + p, with their packed (x, V) words
    (BoundaryView.xv) from the volumes as they stand in bvol."""
    p = wp.tid()
    b = offset + p
    xp = pore_x[p]
    bx[b] = xp
    bv[b] = pore_v[p]
    bxv[b] = wp.vec4(xp[0], xp[1], xp[2], bvol[b])


@wp.kernel
def copy_pore_volume(
    bvol: wp.array(dtype=wp.float32),
    offset: int,
    write_back: int,
    pore_volume: wp.array(dtype=wp.float32),
):
    """write_back = 1: pore_volume[p] = V_(offset+p) (Akinci volume for the coupler);
    write_back = 0: the coupler's pore_volume overrides the boundary volume."""
    p = wp.tid()
    if write_back != 0:
        pore_volume[p] = bvol[offset + p]
    else:
        bvol[offset + p] = pore_volume[p]


@wp.kernel
def copy_pore_force(
    bforce: wp.array(dtype=wp.vec3),
    offset: int,
    pore_force: wp.array(dtype=wp.vec3),
):
    p = wp.tid()
    pore_force[p] = bforce[offset + p]
