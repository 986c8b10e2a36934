"""The liquid: DFSPH (Bender & Koschier 2017) with mixed particle radii (Adams et al. 2007),
Akinci 2012 boundaries (colliders + the coupler's pore particles), XSPH viscosity and wall
friction, Akinci 2013 surface tension / adhesion.

Per step (`step(dt)`), all on the device:
  1. boundary: pore particles copied in, boundary grid + Akinci volumes (when it moved);
  2. neighbours: fluid grid (radix-sorted hash grid), fluid-fluid and fluid-boundary lists;
  3. densities and DFSPH factors alpha;
  4. divergence-free solve (warm-started with half the last k^v);
  5. non-pressure forces: gravity, XSPH viscosity (fluid and boundary neighbours: wall
     friction), cohesion + curvature, adhesion;
  6. velocity prediction;
  7. constant-density solve (warm-started with half the last k);
  8. advection (collider anti-tunnelling ray test, drip speed cap, domain kill box).
The solves are the reference scheme of SPlisHSPlasH's TimeStepDFSPH (one-sided, unrelaxed
Jacobi; see solver/sph/dfsph_bender2017.py); each stops when the average error is below
its tolerance (BK17) and, in the constant-density solve, no particle exceeds
LiquidParams.density_particle_bound times it (or at the iteration cap; the same bound is
optional in the divergence-free solve, LiquidParams.divergence_particle_bound).
Reaction forces on boundary particles go to `boundary_force`; the pore part is copied to
`pore_force` for the coupler.

Public device arrays (capacity C = scene.liquid.capacity; active particles are
0 .. count[0]-1): see the attribute docstrings in `LiquidSolver.__init__`.

Appending particles from outside (the coupler's drips): reserve a slot with
`slot = wp.atomic_add(count, 0, 1)` and an id with `wp.atomic_add(next_id, 0, 1)`; if
slot >= capacity undo the reservation (atomic_sub) and report it; write x, v, mass,
radius (= r0 (m / m0)^(1/3)), ids, density (= rho0), drip_age = 0. Free slots always have
remove_flag = 0 and zero warm-start pressures (`compact` clears them).
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np
import warp as wp
from .build_options import module_options

from .cloth.device_loops import conditional_nodes
from .colliders import ColliderSet
from .neighbors import NeighborList, UniformGrid
from .lanes import device_lanes, laned_dim, use_laned
from .slots import SLOTS, slots_max, slots_max_np
from .host_copies import HostStaging
from .spec import SceneSpec
from .determinism import is_deterministic
from .sph import dfsph_bender2017 as dfsph
from .sph.boundary_akinci2012 import (BOUNDARY_GAMMA, compute_boundary_volume, copy_pore_force,
                                      copy_pore_particles, copy_pore_volume)
from .sph.kernels import SUPPORT_PER_RADIUS
from .sph.sources import SourceSet
from .streams import run_beside, side_stream

wp.set_module_options(module_options("sph"))  # forward-only kernels; fast math per WICK_FAST_MATH

__all__ = ["LiquidSolver"]


# ---- compaction kernels ---------------------------------------------------------------
@wp.kernel
def _mark_keep(count: wp.array(dtype=wp.int32), remove_flag: wp.array(dtype=wp.int32),
               keep: wp.array(dtype=wp.int32)):
    i = wp.tid()
    if i < count[0] and remove_flag[i] == 0:
        keep[i] = 1
    else:
        keep[i] = 0


@wp.kernel
def _scatter_kept(keep: wp.array(dtype=wp.int32), dst: wp.array(dtype=wp.int32),
                  x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3), xo: wp.array(dtype=wp.vec3),
                  mass: wp.array(dtype=wp.float32), radius: wp.array(dtype=wp.float32),
                  density: wp.array(dtype=wp.float32), drip_age: wp.array(dtype=wp.float32),
                  kappa: wp.array(dtype=wp.float32), kappa_v: wp.array(dtype=wp.float32),
                  ids: wp.array(dtype=wp.int32),
                  tx: wp.array(dtype=wp.vec3), tv: wp.array(dtype=wp.vec3), txo: wp.array(dtype=wp.vec3),
                  tmass: wp.array(dtype=wp.float32), tradius: wp.array(dtype=wp.float32),
                  tdensity: wp.array(dtype=wp.float32), tdrip: wp.array(dtype=wp.float32),
                  tkappa: wp.array(dtype=wp.float32), tkappa_v: wp.array(dtype=wp.float32),
                  tids: wp.array(dtype=wp.int32)):
    i = wp.tid()
    if keep[i] == 0:
        return
    k = dst[i]
    tx[k] = x[i]
    tv[k] = v[i]
    txo[k] = xo[i]
    tmass[k] = mass[i]
    tradius[k] = radius[i]
    tdensity[k] = density[i]
    tdrip[k] = drip_age[i]
    tkappa[k] = kappa[i]
    tkappa_v[k] = kappa_v[i]
    tids[k] = ids[i]


@wp.kernel
def _new_count(keep: wp.array(dtype=wp.int32), dst: wp.array(dtype=wp.int32), n: int,
               count: wp.array(dtype=wp.int32), old_count: wp.array(dtype=wp.int32)):
    old_count[0] = count[0]
    count[0] = dst[n - 1] + keep[n - 1]


@wp.kernel
def _gather_back(count: wp.array(dtype=wp.int32), old_count: wp.array(dtype=wp.int32),
                 x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3), xo: wp.array(dtype=wp.vec3),
                 mass: wp.array(dtype=wp.float32), radius: wp.array(dtype=wp.float32),
                 density: wp.array(dtype=wp.float32), drip_age: wp.array(dtype=wp.float32),
                 kappa: wp.array(dtype=wp.float32), kappa_v: wp.array(dtype=wp.float32),
                 ids: wp.array(dtype=wp.int32), remove_flag: wp.array(dtype=wp.int32),
                 tx: wp.array(dtype=wp.vec3), tv: wp.array(dtype=wp.vec3), txo: wp.array(dtype=wp.vec3),
                 tmass: wp.array(dtype=wp.float32), tradius: wp.array(dtype=wp.float32),
                 tdensity: wp.array(dtype=wp.float32), tdrip: wp.array(dtype=wp.float32),
                 tkappa: wp.array(dtype=wp.float32), tkappa_v: wp.array(dtype=wp.float32),
                 tids: wp.array(dtype=wp.int32)):
    i = wp.tid()
    if i < count[0]:
        x[i] = tx[i]
        v[i] = tv[i]
        xo[i] = txo[i]
        mass[i] = tmass[i]
        radius[i] = tradius[i]
        density[i] = tdensity[i]
        drip_age[i] = tdrip[i]
        kappa[i] = tkappa[i]
        kappa_v[i] = tkappa_v[i]
        ids[i] = tids[i]
        remove_flag[i] = 0
    elif i < old_count[0]:
        # freed slots are left clean for whoever appends next
        remove_flag[i] = 0
        kappa[i] = 0.0
        kappa_v[i] = 0.0
        drip_age[i] = -1.0
        mass[i] = 0.0


@wp.kernel
def _begin_speed_max(speed_max: wp.array(dtype=wp.float32)):
    """Fold the last step's largest speed (words 1..SLOTS) into the frame's (word 0), restart
    the step's."""
    speed_max[0] = wp.max(speed_max[0], slots_max(speed_max, 1))
    for k in range(SLOTS):
        speed_max[1 + k] = 0.0


@wp.kernel
def _end_frame_speed_max(speed_max: wp.array(dtype=wp.float32)):
    speed_max[0] = 0.0


@wp.kernel
def _zero_vec3(a: wp.array(dtype=wp.vec3)):
    a[wp.tid()] = wp.vec3(0.0)


# ---- reorder-by-cell kernels (issue 7: memory coherence) -------------------------------
@wp.kernel
def _gather_ordered(gate: wp.array(dtype=wp.int32), count: wp.array(dtype=wp.int32), order: wp.array(dtype=wp.int32),
                    x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3), xo: wp.array(dtype=wp.vec3),
                    mass: wp.array(dtype=wp.float32), radius: wp.array(dtype=wp.float32),
                    density: wp.array(dtype=wp.float32), drip_age: wp.array(dtype=wp.float32),
                    kappa: wp.array(dtype=wp.float32), kappa_v: wp.array(dtype=wp.float32),
                    ids: wp.array(dtype=wp.int32), remove_flag: wp.array(dtype=wp.int32),
                    tx: wp.array(dtype=wp.vec3), tv: wp.array(dtype=wp.vec3), txo: wp.array(dtype=wp.vec3),
                    tmass: wp.array(dtype=wp.float32), tradius: wp.array(dtype=wp.float32),
                    tdensity: wp.array(dtype=wp.float32), tdrip: wp.array(dtype=wp.float32),
                    tkappa: wp.array(dtype=wp.float32), tkappa_v: wp.array(dtype=wp.float32),
                    tids: wp.array(dtype=wp.int32), tflag: wp.array(dtype=wp.int32)):
    """New slot k takes the particle of old slot order[k] (k < count: a permutation of the
    active slots), into the scratch arrays; nothing when gate[0] == 0."""
    k = wp.tid()
    if gate[0] == 0 or k >= count[0]:
        return
    i = order[k]
    tx[k] = x[i]
    tv[k] = v[i]
    txo[k] = xo[i]
    tmass[k] = mass[i]
    tradius[k] = radius[i]
    tdensity[k] = density[i]
    tdrip[k] = drip_age[i]
    tkappa[k] = kappa[i]
    tkappa_v[k] = kappa_v[i]
    tids[k] = ids[i]
    tflag[k] = remove_flag[i]


@wp.kernel
def _copy_back_ordered(gate: wp.array(dtype=wp.int32), count: wp.array(dtype=wp.int32),
                       tx: wp.array(dtype=wp.vec3), tv: wp.array(dtype=wp.vec3), txo: wp.array(dtype=wp.vec3),
                       tmass: wp.array(dtype=wp.float32), tradius: wp.array(dtype=wp.float32),
                       tdensity: wp.array(dtype=wp.float32), tdrip: wp.array(dtype=wp.float32),
                       tkappa: wp.array(dtype=wp.float32), tkappa_v: wp.array(dtype=wp.float32),
                       tids: wp.array(dtype=wp.int32), tflag: wp.array(dtype=wp.int32),
                       x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3), xo: wp.array(dtype=wp.vec3),
                       mass: wp.array(dtype=wp.float32), radius: wp.array(dtype=wp.float32),
                       density: wp.array(dtype=wp.float32), drip_age: wp.array(dtype=wp.float32),
                       kappa: wp.array(dtype=wp.float32), kappa_v: wp.array(dtype=wp.float32),
                       ids: wp.array(dtype=wp.int32), remove_flag: wp.array(dtype=wp.int32)):
    k = wp.tid()
    if gate[0] == 0 or k >= count[0]:
        return
    x[k] = tx[k]
    v[k] = tv[k]
    xo[k] = txo[k]
    mass[k] = tmass[k]
    radius[k] = tradius[k]
    density[k] = tdensity[k]
    drip_age[k] = tdrip[k]
    kappa[k] = tkappa[k]
    kappa_v[k] = tkappa_v[k]
    ids[k] = tids[k]
    remove_flag[k] = tflag[k]


# generic per-slot kernels for registered arrays (`LiquidSolver.register_slot_array`)
@wp.kernel
def _slot_gather(gate: wp.array(dtype=wp.int32), count: wp.array(dtype=wp.int32), order: wp.array(dtype=wp.int32),
                 src: wp.array(dtype=Any), dst: wp.array(dtype=Any)):
    k = wp.tid()
    if gate[0] != 0 and k < count[0]:
        dst[k] = src[order[k]]


@wp.kernel
def _slot_scatter_kept(keep: wp.array(dtype=wp.int32), dst_index: wp.array(dtype=wp.int32),
                       src: wp.array(dtype=Any), dst: wp.array(dtype=Any)):
    i = wp.tid()
    if keep[i] != 0:
        dst[dst_index[i]] = src[i]


@wp.kernel
def _slot_copy(gate: wp.array(dtype=wp.int32), count: wp.array(dtype=wp.int32), src: wp.array(dtype=Any),
               dst: wp.array(dtype=Any)):
    k = wp.tid()
    if gate[0] != 0 and k < count[0]:
        dst[k] = src[k]


@wp.kernel
def _reorder_tick(interval: int, clock: wp.array(dtype=wp.int32), due: wp.array(dtype=wp.int32)):
    """due = 1 on the 1st, (K+1)-th, (2K+1)-th, ... compaction (K = interval); the clock
    counts compactions modulo K."""
    c = clock[0] % interval
    if c == 0:
        due[0] = 1
    else:
        due[0] = 0
    clock[0] = (c + 1) % interval


SLOT_DTYPES = (wp.float32, wp.float64, wp.int32, wp.vec3)
"""Element types `register_slot_array` accepts (the generic kernels' overloads)."""
for _T in SLOT_DTYPES:
    for _k in (_slot_gather, _slot_scatter_kept, _slot_copy):
        wp.overload(_k, {"src": wp.array(dtype=_T), "dst": wp.array(dtype=_T)})
del _T, _k


# --------------------------------------------------------------------------------------
class LiquidSolver:
    """DFSPH liquid with mixed radii, Akinci boundaries and sources (see module docstring)."""

    NO_PARTICLE_BOUND = 3.0e38
    """The per-particle error limit of a solve without one (LiquidParams.*_particle_bound = 0) [-]."""

    MIN_DIVERGENCE_NEIGHBORS = 20
    """Particles with fewer fluid + boundary neighbours get no divergence correction (free
    surface; as in SPlisHSPlasH's DFSPH) [count]."""

    def __init__(self, scene: SceneSpec, device=None, max_fluid_neighbors: int | None = None,
                 max_boundary_neighbors: int | None = None, check_interval: int | None = None):
        self.scene = scene
        self.device = wp.get_device(device)
        self._staging = None
        """Pinned host buffers of frame_state (host_copies.HostStaging), made by its first call."""
        p = scene.liquid
        self.params = p
        if max_fluid_neighbors is None:
            max_fluid_neighbors = int(getattr(p, "max_fluid_neighbors", 64))
        if max_boundary_neighbors is None:
            max_boundary_neighbors = int(getattr(p, "max_boundary_neighbors", 48))
        self.sorted_candidates = bool(getattr(p, "sorted_candidates", True))
        """The liquid and boundary grids keep their sorted points (LiquidParams.sorted_candidates)."""
        self.row_walks = bool(getattr(p, "row_walks", True))
        """The list builds walk the liquid and boundary grids by rows (LiquidParams.row_walks)."""
        self.boundary_near_flags = bool(getattr(p, "boundary_near_flags", False))
        """The boundary grid is dilated, so far queries skip their walk (LiquidParams.boundary_near_flags)."""
        self.grid_reach = 2 if bool(getattr(p, "fine_cells", False)) else 1
        """Cells per support of the liquid and boundary grids, the cells a list build walks on
        each side (LiquidParams.fine_cells: 2, cells of h_max / 2) [count]."""
        lanes = getattr(p, "solver_lanes", 1)
        self.laned = use_laned(lanes)
        """The pressure iterations as the *_laned kernels (LiquidParams.solver_lanes auto or > 1)."""
        self.lanes = device_lanes(lanes, self.device, "liquid.solver_lanes", count=int(p.capacity), most=4)
        """Threads per particle of the laned kernels: solver_lanes on a GPU (auto: by the
        capacity, lanes.device_lanes), 1 on the CPU (where they are the one-thread kernels bit
        for bit)."""
        self.fixed_reactions = is_deterministic(dfsph.apply_pressure)
        """The boundary reactions add up in fixed point (dfsph.add_boundary_force): in Warp's
        deterministic mode (the DFSPH module's, which holds both reaction kernels), whose float
        atomic records a loop over boundary neighbours overflows (solver/determinism.py)."""
        self.r0 = float(p.particle_radius)
        """Nominal particle radius r0 [m]."""
        self.rho0 = float(p.rest_density)
        """Rest density [kg/m^3]."""
        self.h0 = SUPPORT_PER_RADIUS * self.r0
        """Nominal support h0 = 4 r0 [m] (also the boundary particles' support)."""
        self.m0 = p.nominal_mass
        """Nominal particle mass m0 = rho0 (2 r0)^3 [kg]."""
        self.h_max = self.h0 * max(1.0, float(p.mass_max_ratio)) ** (1.0 / 3.0)
        """Largest support radius (grid cell size) [m]."""
        self.gravity = tuple(float(g) for g in scene.gravity)
        """Gravity [m/s^2]."""
        self.capacity = C = int(p.capacity)
        """Capacity C [count]."""
        if check_interval is None:
            check_interval = 1 if self.device.is_cpu else 4
        self.check_interval = int(max(1, check_interval))
        """Solver iterations between host convergence reads in eager CUDA stepping [count]
        (CPU and recorded graphs never read the device; see `_run_loop`)."""
        self.mark = None
        """Optional `mark(stage_name)` called at the end of each sub-stage of `step` (benchmark
        profiling; set by Simulation._device_substep, like the cloth's and the coupler's)."""
        self.boundary_response = None
        """Optional callable(dt) launched after every pressure increment of both solves (the
        warm start's included): it may rewrite `boundary_v` from the reactions summed so far in
        `boundary_force` / `boundary_force_fixed`, so the boundary yields inside the iterations
        (the coupler's compliant pores, (A6) of coupling/added_mass.py). None: a rigid
        boundary within the step, as in BK17. Device launches only (it is recorded in the
        step's graph)."""
        d = self.device

        # ---- public particle arrays ---------------------------------------------------
        self.x = wp.zeros(C, dtype=wp.vec3, device=d)
        """Liquid positions [m], vec3[C]."""
        self.v = wp.zeros(C, dtype=wp.vec3, device=d)
        """Liquid velocities [m/s], vec3[C]."""
        self.mass = wp.zeros(C, dtype=wp.float32, device=d)
        """Particle masses [kg], float32[C]."""
        self.radius = wp.zeros(C, dtype=wp.float32, device=d)
        """Particle radii r_i [m], float32[C] (support h_i = 4 r_i; r_i = r0 (m_i/m0)^(1/3))."""
        self.ids = wp.zeros(C, dtype=wp.int32, device=d)
        """Unique particle ids (never reused), int32[C]."""
        self.density = wp.zeros(C, dtype=wp.float32, device=d)
        """SPH densities of the last step [kg/m^3], float32[C]."""
        self.count = wp.zeros(1, dtype=wp.int32, device=d)
        """Active particle count, int32[1] (active particles are 0 .. count-1)."""
        self.next_id = wp.zeros(1, dtype=wp.int32, device=d)
        """Next unused particle id, int32[1]."""
        self.remove_flag = wp.zeros(C, dtype=wp.int32, device=d)
        """1 = remove at the next `compact()`, int32[C]."""
        self.drip_age = wp.full(C, -1.0, dtype=wp.float32, device=d)
        """Time since the particle was emitted as a drip [s], float32[C]; < 0 for non-drips."""
        self.x_old = wp.zeros(C, dtype=wp.vec3, device=d)
        """Positions at the start of the last advection [m], vec3[C] (for swept tests)."""
        self.emitted_mass = wp.zeros(1, dtype=wp.float64, device=d)
        """Running total of mass injected by sources [kg], float64[1] (device)."""
        self.emitted_mass_total = 0.0
        """Same total accumulated on the host [kg] (float64)."""
        self.killed_mass = wp.zeros(1, dtype=wp.float64, device=d)
        """Running total of mass removed by the domain kill box [kg], float64[1]."""
        self.killed_count = wp.zeros(1, dtype=wp.int32, device=d)
        """Running number of particles removed by the kill box, int32[1]."""

        # ---- internal per-particle arrays --------------------------------------------
        self.support = wp.zeros(C, dtype=wp.float32, device=d)
        """Support radii h_i = 4 r_i [m], float32[C]."""
        self.vv = wp.zeros(C, dtype=wp.vec4, device=d)
        """(v_i, m_i / rho0) packed for the DFSPH residuals [m/s, m^3], vec4[C]: written at the
        start of each step and kept with v through the solves (FluidView.vv; not a slot array)."""
        self.xh = wp.zeros(C, dtype=wp.vec4, device=d)
        """(x_i, h_i) packed for the DFSPH neighbour loops [m], vec4[C]: written with the
        supports at the start of each step, read until its advection (not a slot array: never
        carried across a compaction)."""
        self.alpha = wp.zeros(C, dtype=wp.float32, device=d)
        """DFSPH factor alpha_i [m^2], float32[C]."""
        self.kappa = wp.zeros(C, dtype=wp.float32, device=d)
        """Accumulated constant-density pressure k_i = rho0 p_i / rho_i^2 [m^2/s^2] (warm start)."""
        self.kappa_v = wp.zeros(C, dtype=wp.float32, device=d)
        """Accumulated divergence-free pressure k^v_i [m^2/s^2] (warm start)."""
        self._dk = wp.zeros(C, dtype=wp.vec2, device=d)
        """(dk_i, V_i) of the current pressure iteration [m^2/s^2, m^3], vec2[C]: the increment of
        k (or k^v) and the particle's volume m_i / rho0, read together by the pressure increment
        (dfsph_bender2017.put_dk)."""
        self.accel = wp.zeros(C, dtype=wp.vec3, device=d)
        """Non-pressure acceleration of the last step [m/s^2], vec3[C]."""
        self.normal = wp.zeros(C, dtype=wp.vec3, device=d)
        """Akinci 2013 surface normals [-], vec3[C]."""
        self.n_neighbors = wp.zeros(C, dtype=wp.int32, device=d)
        """Fluid + boundary neighbour count, int32[C]."""
        self._err = wp.zeros(int(dfsph.ERR_SLOTS), dtype=wp.float32, device=d)
        """Residual sum of the running solve iteration, in ERR_SLOTS words (dfsph), float32[32]."""
        self._err_max = wp.zeros(int(dfsph.ERR_SLOTS), dtype=wp.float32, device=d)
        """Largest residual of the running solve iteration, in ERR_SLOTS words, float32[32]."""
        self.solve_iterations = wp.zeros(2, dtype=wp.int32, device=d)
        """Iterations of the last divergence-free [0] and constant-density [1] solve, int32[2]
        (device; read by `stats()`)."""
        self.solve_residual = wp.zeros(4, dtype=wp.float32, device=d)
        """Last residuals of the last solves, float32[4]: divergence average, divergence
        largest, density average, density largest (fraction of rho0 per step) (device)."""
        self.not_converged = wp.zeros(1, dtype=wp.int32, device=d)
        """Loop flag of the running solve, int32[1]: 1 while it continues (the
        `wp.capture_while` condition; set by `dfsph.check_convergence` from the residuals,
        the iteration count and the min / max iteration caps)."""
        self._live = wp.zeros(1, dtype=wp.int32, device=d)
        self.fused_warm_start = bool(getattr(p, "fused_warm_start", True))
        """The divergence solve's warm start runs in the densities' pass (LiquidParams.fused_warm_start)."""
        self.fused_normals = bool(getattr(p, "fused_normals", False))
        """The surface normals are summed in the divergence solve's warm-start increment (LiquidParams.fused_normals)."""
        self.solve_unroll = max(1, int(getattr(p, "solve_unroll", 1)))
        """Pressure iterations per pass of a solve's device loop (LiquidParams.solve_unroll;
        1: the loop's condition after every iteration) [count]."""
        self._gate_live = wp.zeros(1, dtype=wp.int32, device=d)
        """Whether the gated iteration of an unrolled loop pass runs, int32[1] (copied from the
        loop flag by its residual kernel, read by its increment and (A6)'s yield)."""
        self.speed_max = wp.zeros(1 + int(SLOTS), dtype=wp.float32, device=d)
        """Largest particle speed [m/s], float32[1 + SLOTS]: [0] of the frame so far (before the
        last step; `end_frame()` reads and resets it), [1:] of the last step, spread over SLOTS
        words (solver/slots.py; the step's maximum is the largest of them)."""
        self._last_dt = 0.0

        # compaction scratch
        self._keep = wp.zeros(C, dtype=wp.int32, device=d)
        self._dst = wp.zeros(C, dtype=wp.int32, device=d)
        self._old_count = wp.zeros(1, dtype=wp.int32, device=d)
        self._tmp_vec = [wp.zeros(C, dtype=wp.vec3, device=d) for _ in range(3)]
        self._tmp_f = [wp.zeros(C, dtype=wp.float32, device=d) for _ in range(6)]
        self._tmp_i = wp.zeros(C, dtype=wp.int32, device=d)
        # reorder by cell (issue 7; `reorder_by_cell`, run from `compact`)
        self.reorder_interval = int(getattr(p, "reorder_interval", 0) or 0)
        """Reorder the particles by cell every `reorder_interval` compactions (substeps), 0 =
        never [count] (LiquidParams.reorder_interval)."""
        self.reorder_clock = wp.zeros(1, dtype=wp.int32, device=d)
        """Compactions since the last reorder, modulo `reorder_interval`, int32[1] (device: the
        schedule also holds when `compact` is replayed from a graph; saved in `state_dict`, so a
        resumed shot reorders at the same substeps) [count]."""
        self._reorder_due = wp.zeros(1, dtype=wp.int32, device=d)
        self._one = wp.ones(1, dtype=wp.int32, device=d)
        self._slot_arrays = []
        """Registered per-slot arrays of other modules with their scratch (`register_slot_array`)."""
        self._slot_scratch = {wp.vec3: self._tmp_vec[0], wp.float32: self._tmp_f[0], wp.int32: self._tmp_i}

        # ---- colliders and boundary particles ----------------------------------------
        self.colliders = ColliderSet(scene.colliders, d)
        """All collider meshes (shared with the cloth)."""
        faces, barys = [], []
        for ci, c in enumerate(scene.colliders):
            if c.boundary_face is None or c.boundary_bary is None:
                raise ValueError(
                    f"collider {c.name!r} has no boundary samples; run "
                    "wick.io.sampling.prepare_scene(scene) before building the solver")
            t0 = self.colliders.ranges[ci][3]
            faces.append(np.asarray(c.boundary_face, np.int32) + t0)
            barys.append(np.asarray(c.boundary_bary, np.float32).reshape(-1, 3))
        self.collider_boundary_count = int(sum(f.shape[0] for f in faces))
        """Collider boundary particles B_c [count]."""
        self.boundary_face = wp.array(np.concatenate(faces) if faces else np.zeros(0, np.int32),
                                      dtype=wp.int32, device=d)
        """Global collider triangle of each collider boundary particle, int32[B_c]."""
        self.boundary_bary = wp.array(np.concatenate(barys) if barys else np.zeros((0, 3), np.float32),
                                      dtype=wp.vec3, device=d)
        """Barycentric weights of each collider boundary particle, vec3[B_c]."""
        self.pore_count = 0
        """Pore particles P handed in by the coupler [count]."""
        self._pore_x = self._pore_v = self._pore_volume = None
        self._pore_volume_from_coupler = False
        self.pore_force = wp.zeros(0, dtype=wp.vec3, device=d)
        """Reaction force of the liquid on each pore particle over the last step [N], vec3[P]."""
        self._alloc_boundary()

        # ---- neighbour search ---------------------------------------------------------
        self.fluid_grid = UniformGrid(C, self.h_max / self.grid_reach, d, sorted_points=self.sorted_candidates,
                                      row_walks=self.row_walks, reach=self.grid_reach)
        """Grid over the liquid particles (cell = largest support, half of it with
        LiquidParams.fine_cells; with LiquidParams.sorted_candidates each slot's (x, h) too)."""
        coop = bool(getattr(p, "cooperative_lists", False))
        ll = getattr(p, "list_lanes", 1)
        self.list_lanes = (device_lanes(ll, d, "liquid.list_lanes", count=C, most=8) if use_laned(ll) else 0)
        """Threads per particle of the neighbour-list builds (LiquidParams.list_lanes: 0 = the
        one-thread kernel; on the CPU 1 for any laned setting) [count]."""
        self.fluid_neighbors = NeighborList(C, max_fluid_neighbors, d, cooperative=coop, lanes=self.list_lanes)
        """Fluid-fluid neighbour lists (self excluded)."""
        self.boundary_neighbors = NeighborList(C, max_boundary_neighbors, d, cooperative=coop,
                                               lanes=self.list_lanes)
        """Fluid-boundary neighbour lists."""
        self._side_stream = side_stream(d, bool(getattr(p, "concurrent_lists", True)))
        """Second CUDA stream for the fluid-boundary lists (LiquidParams.concurrent_lists), or None."""

        # ---- sources ------------------------------------------------------------------
        self.sources = SourceSet(scene.sources, self.r0, self.rho0, d)

        # ---- parameters derived -------------------------------------------------------
        fd = float(scene.frame_dt)
        self.drip_limit_age = float(scene.porous.drip_limit_frames) * fd
        """Age below which a drip has its speed and density limited [s]."""
        self.drip_max_speed = float(scene.porous.drip_max_speed)
        """Speed cap of young drips [m/s]."""
        self._use_domain = p.domain_min is not None and p.domain_max is not None
        self._domain = (tuple(p.domain_min) if self._use_domain else (0.0, 0.0, 0.0),
                        tuple(p.domain_max) if self._use_domain else (0.0, 0.0, 0.0))
        self._cfl_warned = False
        self._overflow_warned = False
        self._stats = {
            "divergence_iterations": 0, "density_iterations": 0,
            "divergence_error": 0.0, "density_error": 0.0, "max_speed": 0.0,
            "divergence_error_max": 0.0, "density_error_max": 0.0,
            "cfl_dt": float("inf"), "neighbor_overflow": 0, "steps": 0,
        }
        self._stats_fresh = True

    # ----------------------------------------------------------------------------------
    def _alloc_boundary(self):
        d = self.device
        n = self.collider_boundary_count + self.pore_count
        self.boundary_count = n
        """Boundary particles B = B_c + P [count] (colliders first, then pores)."""
        self.boundary_x = wp.zeros(n, dtype=wp.vec3, device=d)
        """Boundary particle positions [m], vec3[B]."""
        self.boundary_v = wp.zeros(n, dtype=wp.vec3, device=d)
        """Boundary particle velocities [m/s], vec3[B]."""
        self.boundary_volume = wp.zeros(n, dtype=wp.float32, device=d)
        """Akinci 2012 volumes V_b [m^3], float32[B]."""
        self.boundary_xv = wp.zeros(n, dtype=wp.vec4, device=d)
        """(x_b, V_b) of the boundary particles packed for the DFSPH loops [m, m^3], vec4[B]
        (dfsph.pack_boundary, after every boundary update)."""
        self.boundary_force = wp.zeros(n, dtype=wp.vec3, device=d)
        """Reaction force of the liquid on each boundary particle over the last step [N], vec3[B]."""
        self.boundary_force_fixed = wp.zeros(3 * n if self.fixed_reactions else 1, dtype=wp.int64, device=d)
        """The same being summed in fixed point (dfsph.FORCE_FIXED_SCALE per N) with
        `fixed_reactions`, int64[3 B]; else one element."""
        self.boundary_support = wp.full(max(n, 1), self.h0, dtype=wp.float32, device=d)
        self._boundary_count_dev = wp.array([n], dtype=wp.int32, device=d)
        self.boundary_grid = UniformGrid(max(n, 1), self.h_max / self.grid_reach, d,
                                         sorted_points=self.sorted_candidates, row_walks=self.row_walks,
                                         dilate=self.boundary_near_flags, reach=self.grid_reach)
        """Grid over the boundary particles (with LiquidParams.sorted_candidates each slot's
        (x, h) too)."""
        self._boundary_dirty = True
        if self.collider_boundary_count > 0:
            self.colliders.eval_samples(self.boundary_face, self.boundary_bary,
                                        self.boundary_x, self.boundary_v, 0)

    def set_pore_particles(self, pore_x: wp.array, pore_v: wp.array, pore_volume: wp.array,
                           compute_volume: bool = True):
        """Register the coupler's pore particles (arrays owned by the coupler, size P).

        They are boundary particles for the liquid from the next `step` on; their positions
        and velocities are read every step. With `compute_volume` (default) the solver
        writes the Akinci volume of each pore particle into `pore_volume` every step (so the
        coupler's porous model uses the same V_i as DFSPH); otherwise `pore_volume` is read
        and used as given. The reaction forces land in `pore_force` [N] vec3[P]."""
        P = int(pore_x.shape[0])
        if pore_v.shape[0] != P or pore_volume.shape[0] != P:
            raise ValueError("set_pore_particles: pore_x, pore_v and pore_volume must have one size")
        self._pore_x, self._pore_v, self._pore_volume = pore_x, pore_v, pore_volume
        self._pore_volume_from_coupler = not compute_volume
        self.pore_count = P
        self.pore_force = wp.zeros(P, dtype=wp.vec3, device=self.device)
        self._alloc_boundary()

    # ----------------------------------------------------------------------------------
    def update_colliders(self, t: float):
        """Move animated colliders to time t [s]; boundary particles follow."""
        if not self.colliders.animated:
            return
        self.colliders.update(t)
        if self.collider_boundary_count > 0:
            self.colliders.eval_samples(self.boundary_face, self.boundary_bary,
                                        self.boundary_x, self.boundary_v, 0)
        self._boundary_dirty = True

    def emit_sources(self, t: float, dt: float):
        """Append the particles the sources emit during [t, t + dt)."""
        self.emitted_mass_total += self.sources.emit(self, float(t), float(dt))

    # ----------------------------------------------------------------------------------
    def _views(self):
        F = dfsph.FluidView()
        F.x, F.v, F.mass, F.h, F.xh, F.vv = self.x, self.v, self.mass, self.support, self.xh, self.vv
        F.density, F.alpha, F.count = self.density, self.alpha, self.count
        B = dfsph.BoundaryView()
        B.x, B.v, B.volume, B.force = self.boundary_x, self.boundary_v, self.boundary_volume, self.boundary_force
        B.xv = self.boundary_xv
        B.force_fixed, B.fixed = self.boundary_force_fixed, 1 if self.fixed_reactions else 0
        B.h = self.h0
        N = dfsph.NeighborView()
        fn, bn = self.fluid_neighbors, self.boundary_neighbors
        N.f_count, N.f_list, N.f_stride = fn.count, fn.list, fn.stride
        N.b_count, N.b_list, N.b_stride = bn.count, bn.list, bn.stride
        return F, B, N

    def _update_boundary(self):
        d = self.device
        nb = self.boundary_count
        if nb == 0:
            return
        if self.fixed_reactions:  # (boundary_force is then written whole from it after the step)
            self.boundary_force_fixed.zero_()
        else:
            wp.launch(_zero_vec3, dim=nb, inputs=[self.boundary_force], device=d)
        P = self.pore_count
        off = self.collider_boundary_count
        moved = self._boundary_dirty  # colliders moved (or first call)
        if P > 0:  # pore particles follow the cloth every substep: the grid is rebuilt
            wp.launch(copy_pore_particles, dim=P, inputs=[self._pore_x, self._pore_v, off, self.boundary_volume],
                      outputs=[self.boundary_x, self.boundary_v, self.boundary_xv], device=d)
        if not (moved or P > 0):
            return
        self.boundary_grid.build(self.boundary_x, self._boundary_count_dev, h=self.boundary_support)
        pack = True  # (x, V) words of every boundary particle to repack (after the volumes)
        if P > 0 and self._pore_volume_from_coupler:
            # collider volumes from the collider particles only, when they moved (static
            # colliders: once); the pore particles' volumes are the coupler's
            if moved and off > 0:
                wp.launch(compute_boundary_volume, dim=off,
                          inputs=[self.boundary_x, off, self.boundary_grid.view, self.h0, BOUNDARY_GAMMA, off],
                          outputs=[self.boundary_volume], device=d)
            if moved:
                wp.launch(copy_pore_volume, dim=P, inputs=[self.boundary_volume, off, 0, self._pore_volume],
                          device=d)
            pack = moved  # (else no volume changed: copy_pore_particles packed the pores' words)
        else:
            wp.launch(compute_boundary_volume, dim=nb,
                      inputs=[self.boundary_x, nb, self.boundary_grid.view, self.h0, BOUNDARY_GAMMA, nb],
                      outputs=[self.boundary_volume], device=d)
            if P > 0:
                wp.launch(copy_pore_volume, dim=P, inputs=[self.boundary_volume, off, 1, self._pore_volume],
                          device=d)
        if pack:
            wp.launch(dfsph.pack_boundary, dim=nb, inputs=[self.boundary_x, self.boundary_volume],
                      outputs=[self.boundary_xv], device=d)
        self._boundary_dirty = False

    def _solve(self, F, B, N, dt, kind: str):
        """Warm-started Jacobi loop of the divergence-free ('divergence') or constant-density
        ('density') solve (BK17 Alg. 2 / 3), as a device loop: the iteration count, the
        residuals and the loop flag stay on the device (`solve_iterations`, `solve_residual`,
        `not_converged`); see `_run_loop` for how the loop is driven."""
        d = self.device
        C = self.capacity
        p = self.params
        if kind == "divergence":
            slot, kap = 0, self.kappa_v
            tol, it_min, it_max = p.divergence_tolerance, p.min_divergence_iterations, p.max_divergence_iterations
            scale = dt  # average |D_i| dt: density-ratio change per step
            bound = float(p.divergence_particle_bound)
        else:
            slot, kap = 1, self.kappa
            tol, it_min, it_max = p.density_tolerance, p.min_density_iterations, p.max_density_iterations
            scale = 1.0
            bound = float(p.density_particle_bound)
        # a single particle's error above bound x tol keeps the loop going (0: the average alone)
        max_tol = bound * tol if bound > 0.0 else self.NO_PARTICLE_BOUND
        it_cap = max(int(it_max), 1)  # at least one iteration
        wp.launch(dfsph.begin_solve, dim=1,
                  inputs=[slot, self.solve_iterations, self.not_converged, self._live, self._err, self._err_max],
                  device=d)
        # (liquid.solver_lanes: the warm start, residual and pressure kernels with `lanes` threads
        # per particle; one lane: the one-thread sums)
        lanes, CL = self.lanes, laned_dim(C, self.lanes)
        # warm start (Bender & Koschier 2017): apply part of last step's pressure first
        if kind == "divergence" and self.fused_warm_start:
            pass  # (the warm start ran with the densities: compute_density_alpha_warm_laned)
        elif kind == "divergence":
            wp.launch(dfsph.warm_start_divergence_laned, dim=CL,
                      inputs=[F, B, N, self.rho0, dfsph.WARM_START_FACTOR, self.MIN_DIVERGENCE_NEIGHBORS,
                              self.n_neighbors, kap, self._dk, lanes], device=d)
        else:
            wp.launch(dfsph.warm_start_density_laned, dim=CL,
                      inputs=[F, B, N, self.rho0, dt, dfsph.WARM_START_FACTOR, self.drip_age, self.drip_limit_age,
                              kap, self._dk, lanes], device=d)

        def apply():
            if self.laned:
                wp.launch(dfsph.apply_pressure_laned, dim=CL,
                          inputs=[F, B, N, self.rho0, dt, self._dk, kap, self._live, lanes], device=d)
            else:
                wp.launch(dfsph.apply_pressure, dim=C, inputs=[F, B, N, self.rho0, dt, self._dk, kap, self._live],
                          device=d)
            if self.boundary_response is not None:  # (a compliant boundary: the cloth's pores, A6)
                self.boundary_response(dt)

        if kind == "divergence" and self._normals_in_warm_start():
            # (LiquidParams.fused_normals: the surface normals summed in this increment's pass)
            L = lanes if self.laned else 1
            wp.launch(dfsph.apply_pressure_normals_laned, dim=laned_dim(C, L),
                      inputs=[F, B, N, self.rho0, dt, self._dk, kap, self._live, L, self.normal], device=d)
            if self.boundary_response is not None:
                self.boundary_response(dt)
        else:
            apply()
        loop_on_device = self._loop_on_device()

        def iteration():
            if kind == "divergence":
                args = [F, B, N, self.rho0, dt, self.MIN_DIVERGENCE_NEIGHBORS, self.n_neighbors, self._dk, self._err,
                        self._err_max, self.not_converged]
                if self.laned:
                    wp.launch(dfsph.compute_divergence_residual_laned, dim=CL, inputs=args + [lanes], device=d)
                else:
                    wp.launch(dfsph.compute_divergence_residual, dim=C, inputs=args, device=d)
            else:
                args = [F, B, N, self.rho0, dt, self.drip_age, self.drip_limit_age, self._dk, self._err,
                        self._err_max, self.not_converged]
                if self.laned:
                    wp.launch(dfsph.compute_density_residual_laned, dim=CL, inputs=args + [lanes], device=d)
                else:
                    wp.launch(dfsph.compute_density_residual, dim=C, inputs=args, device=d)
            # the increment is applied in every iteration, the last one included (BK17 Alg. 2/3)
            if loop_on_device:  # (the body runs only while active: the check rides on the increment)
                L = lanes if self.laned else 1
                wp.launch(dfsph.apply_pressure_laned_checked, dim=laned_dim(C, L),
                          inputs=[F, B, N, self.rho0, dt, self._dk, kap, self._err, self._err_max, float(scale),
                                  float(tol), float(max_tol), int(it_min), it_cap, slot, self.solve_iterations,
                                  self.solve_residual, self.not_converged, L], device=d)
                if self.boundary_response is not None:
                    self.boundary_response(dt)
                return
            wp.launch(dfsph.check_convergence, dim=1,
                      inputs=[self._err, self._err_max, self.count, float(scale), float(tol),
                              float(max_tol), int(it_min), it_cap, slot,
                              self.solve_iterations, self.solve_residual, self.not_converged, self._live],
                      device=d)
            apply()

        def gated():
            # an iteration that does nothing once the solve stopped (the residual copies the flag
            # to _gate_live; the increment and the yield read it): bitwise `iteration` otherwise
            L = lanes if self.laned else 1  # (one lane: the one-thread kernels' sums, bit for bit)
            CLg, live = laned_dim(C, L), self._gate_live
            if kind == "divergence":
                wp.launch(dfsph.compute_divergence_residual_gated, dim=CLg,
                          inputs=[F, B, N, self.rho0, dt, self.MIN_DIVERGENCE_NEIGHBORS, self.n_neighbors, self._dk,
                                  self._err, self._err_max, self.not_converged, L, live], device=d)
            else:
                wp.launch(dfsph.compute_density_residual_gated, dim=CLg,
                          inputs=[F, B, N, self.rho0, dt, self.drip_age, self.drip_limit_age, self._dk, self._err,
                                  self._err_max, self.not_converged, L, live], device=d)
            wp.launch(dfsph.apply_pressure_laned_gated, dim=CLg,
                      inputs=[F, B, N, self.rho0, dt, self._dk, kap, self._err, self._err_max, float(scale),
                              float(tol), float(max_tol), int(it_min), it_cap, slot, self.solve_iterations,
                              self.solve_residual, self.not_converged, L, live], device=d)
            if self.boundary_response is not None:
                self.boundary_response(dt, live)

        U = self.solve_unroll if loop_on_device else 1
        if U > 1:
            # LiquidParams.solve_unroll: the first iteration ahead of the loop (always live:
            # begin_solve raised the flag, it_cap >= 1), then U iterations per pass of the loop,
            # the U - 1 after the first gated, so the loop's condition is met (a conditional
            # node's round trip in a CUDA graph) once per U iterations instead of once per one
            iteration()

            def body():
                iteration()
                for _ in range(U - 1):
                    gated()

            self._run_loop(body, it_cap)
        else:
            self._run_loop(iteration, it_cap)

    def _normals_in_warm_start(self) -> bool:
        """The surface normals are summed in the divergence solve's warm-start increment
        (LiquidParams.fused_normals, with surface tension on)."""
        return bool(self.fused_normals and float(self.params.surface_tension) != 0.0)

    def _loop_on_device(self) -> bool:
        """`_run_loop` is a `wp.capture_while` (the CPU, or a CUDA graph with conditional
        nodes): its body runs only while the flag is up, so each iteration's convergence check
        is folded into its pressure increment (dfsph.apply_pressure_laned_checked: one launch less
        per iteration, the same arithmetic)."""
        d = self.device
        return bool(d.is_cpu or conditional_nodes(d))

    def _run_loop(self, body, max_passes: int):
        """`while not_converged[0]: body()` without a host round trip where possible:

        * CPU (eager or recording a graph) and CUDA graphs with conditional nodes (CUDA 12.4+):
          `wp.capture_while` (on the CPU, eager, it reads the flag in place: no copy, no sync;
          in a graph it is a conditional node and the device decides);
        * CUDA recording without conditional nodes: `max_passes` passes; the passes after the
          stop do nothing (their kernels return at once on the flag), same result;
        * CUDA eager: passes in groups of `check_interval`, the flag read once per group
          (the only host read of a solve; extra passes of a group do nothing).
        """
        d = self.device
        if self._loop_on_device():
            wp.capture_while(self.not_converged, body)
        elif d.is_capturing:
            for _ in range(max_passes):
                body()
        else:
            done = 0
            while done < max_passes:
                for _ in range(min(self.check_interval, max_passes - done)):
                    body()
                done += self.check_interval
                if done < max_passes and int(self.not_converged.numpy()[0]) == 0:
                    break

    def step(self, dt: float):
        """Advance the liquid by dt [s] (one substep).

        No host read, no allocation, and the same launches whatever the solves do (their
        loops run on the device: `_run_loop`), so the step can be recorded in a graph:
        `capture_step` / `replay_step` (tests/test_sph_nosync.py). Host-side flags that
        change what is launched: `_boundary_dirty` (set by `update_colliders` of animated
        colliders and by pore particles every step) and the static parameters."""
        self._launch_step(float(dt))
        self._after_step(float(dt))

    def capture_step(self, dt: float):
        """Record the device work of `step(dt)` into a graph (not run) and return it
        (`wp.Graph`). dt is baked in; the graph stays valid while the arrays are not re-bound
        (`set_pore_particles`) and the boundary's dirty state is what it was when recorded
        (record after `update_colliders`, as in the substep). Raises what the capture raises."""
        with wp.ScopedCapture(device=self.device, force_module_load=False) as cap:
            self._launch_step(float(dt))
        return cap.graph

    def replay_step(self, graph, dt: float):
        """`step(dt)` from a graph of `capture_step(dt)` (one graph launch)."""
        wp.capture_launch(graph)
        self._after_step(float(dt))

    def _after_step(self, dt: float):
        # statistics stay on the device (iterations, residuals, speeds): `stats()` reads them,
        # `end_frame()` checks the CFL condition once per frame
        self._last_dt = dt
        self._stats["steps"] += 1
        self._stats_fresh = False

    def step_lists(self, dt: float):
        """The first part of `step(dt)`: the boundary update, the supports, the grids and the
        neighbour lists (steps 1-2). `step_solves(dt)` must follow before anything else of the
        liquid runs (Simulation._beside_liquid_parts with CouplingParams.side_after_lists)."""
        self._launch_lists(float(dt))

    def step_solves(self, dt: float):
        """The rest of `step(dt)` after `step_lists(dt)`: the densities, both DFSPH solves, the
        non-pressure forces, advection (steps 3-8) and the host bookkeeping."""
        self._launch_solves(float(dt))
        self._after_step(float(dt))

    def _launch_step(self, dt: float):
        self._launch_lists(dt)
        self._launch_solves(dt)

    def _launch_lists(self, dt: float):
        d = self.device
        C = self.capacity
        dt = float(dt)
        mark = self.mark or (lambda name: None)
        # 1. boundary particles (pores copied in, grid + Akinci volumes when moved) and 2. the
        # neighbours. The boundary's sort and its lists read nothing of the fluid's but the
        # supports: with liquid.concurrent_lists they run on the side stream beside the fluid
        # grid's sort and lists (in turn with a profiler, which marks the boundary's stage)
        profiled = self.mark is not None
        if profiled:
            self._update_boundary()
            mark("sph_boundary")
        wp.launch(dfsph.compute_support, dim=C,
                  inputs=[self.radius, self.count, SUPPORT_PER_RADIUS, self.x, self.v, self.mass, self.rho0],
                  outputs=[self.support, self.xh, self.vv], device=d)

        def boundary():
            if not profiled:
                self._update_boundary()
            if self.boundary_count > 0:  # needs only the supports and the boundary grid (step 1)
                self.boundary_neighbors.build(self.x, self.support, self.count, self.boundary_grid, self.boundary_x,
                                              self.boundary_support, exclude_self=False)

        join = run_beside(self._side_stream if self.boundary_count > 0 else None, d, boundary)
        self.fluid_grid.build(self.x, self.count, h=self.support)
        # (the candidates read as packed (x, h) words: reading x and h apart measured 3 % slower
        # on an H200, twelfth session, 4.89 -> 5.04 ms per frame of fig1_full's neighbour search)
        self.fluid_neighbors.build(self.x, self.support, self.count, self.fluid_grid,
                                   self.x, self.support, exclude_self=True, pxh=self.xh)
        join()
        mark("sph_neighbor_search")

    def _launch_solves(self, dt: float):
        """Steps 3-8 of `_launch_step`: after the grids and lists of `_launch_lists`."""
        d = self.device
        C = self.capacity
        dt = float(dt)
        mark = self.mark or (lambda name: None)
        F, B, N = self._views()
        # 3. densities and factors alpha
        L, CL = self.lanes, laned_dim(C, self.lanes)  # (liquid.solver_lanes; 1: the one-thread sums)
        if self.fused_warm_start:  # (with the divergence solve's warm start: LiquidParams.fused_warm_start)
            wp.launch(dfsph.compute_density_alpha_warm_laned, dim=CL,
                      inputs=[F, B, N, self.rho0, self.n_neighbors, L, dfsph.WARM_START_FACTOR,
                              self.MIN_DIVERGENCE_NEIGHBORS, self.kappa_v, self._dk], device=d)
        else:
            wp.launch(dfsph.compute_density_alpha_laned, dim=CL, inputs=[F, B, N, self.rho0, self.n_neighbors, L],
                      device=d)
        mark("sph_density_alpha")
        # 4. divergence-free solve
        self._solve(F, B, N, dt, "divergence")
        mark("sph_divergence_solve")
        # 5. non-pressure forces
        p = self.params
        if p.surface_tension != 0.0 and not self._normals_in_warm_start():
            wp.launch(dfsph.compute_normals_laned, dim=CL, inputs=[F, N, self.normal, L], device=d)
        wp.launch(dfsph.compute_non_pressure_accel_laned, dim=CL,
                  inputs=[F, B, N, self.rho0, dt, wp.vec3(*self.gravity), float(p.xsph_viscosity),
                          float(p.surface_tension), float(p.adhesion), self.normal, self.accel, L],
                  device=d)
        # 6. velocity prediction
        wp.launch(dfsph.predict_velocity, dim=C, inputs=[self.count, dt, self.accel, self.v, self.vv], device=d)
        mark("sph_non_pressure")
        # 7. constant-density solve
        self._solve(F, B, N, dt, "density")
        # 7b. the nozzles' barrels move their particles at the nozzle velocity
        self.sources.hold(self, dt)
        mark("sph_density_solve")
        # 8. advection
        wp.launch(_begin_speed_max, dim=1, inputs=[self.speed_max], device=d)
        mesh_id = self.colliders.mesh.id if self.colliders.mesh is not None else wp.uint64(0)
        wp.launch(dfsph.advect, dim=C,
                  inputs=[self.count, dt, self.x, self.v, self.radius, self.mass, self.drip_age,
                          self.drip_limit_age, self.drip_max_speed, mesh_id,
                          1 if self._use_domain else 0, wp.vec3(*self._domain[0]), wp.vec3(*self._domain[1]),
                          self.remove_flag, self.killed_mass, self.killed_count, self.x_old, self.speed_max],
                  device=d)
        if self.fixed_reactions and self.boundary_count > 0:  # (the step's reactions are all in)
            wp.launch(dfsph.boundary_force_from_fixed, dim=self.boundary_count,
                      inputs=[self.boundary_force_fixed], outputs=[self.boundary_force], device=d)
        if self.pore_count > 0:
            wp.launch(copy_pore_force, dim=self.pore_count,
                      inputs=[self.boundary_force, self.collider_boundary_count], outputs=[self.pore_force],
                      device=d)
        mark("sph_advect")

    def frame_check_reads(self) -> dict:
        """The device words that `end_frame` and `stats` read, as (array, count) by name, for
        one batched copy of a frame's checks (Simulation.end_frame_checks, host_copies)."""
        return {"liquid.sources_overflow": (self.sources.overflow, 2),
                "liquid.fluid_overflow": (self.fluid_neighbors.overflow, 1),
                "liquid.boundary_overflow": (self.boundary_neighbors.overflow, 1),
                "liquid.speed_max": (self.speed_max, self.speed_max.shape[0]),
                "liquid.solve_iterations": (self.solve_iterations, 2),
                "liquid.solve_residual": (self.solve_residual, 4),
                "liquid.count": (self.count, 1),
                "liquid.killed_mass": (self.killed_mass, 1)}

    def _check_neighbor_overflow(self, t: float, host=None):
        """Warn once when a neighbour list dropped neighbours (two int reads per frame, or
        `host`: the words of `frame_check_reads` already on the host)."""
        for lst, key, name in ((self.fluid_neighbors, "liquid.max_fluid_neighbors", "liquid.fluid_overflow"),
                               (self.boundary_neighbors, "liquid.max_boundary_neighbors", "liquid.boundary_overflow")):
            n = int(lst.overflow.numpy()[0] if host is None else host[name][0])
            if n > 0:
                self._overflow_warned = True
                warnings.warn(
                    f"liquid: a particle had {n} neighbours but the lists keep {lst.max_neighbors} "
                    f"(by t={t:.6g} s); the rest were dropped: raise {key} to at least {n}",
                    RuntimeWarning, stacklevel=3)
                return

    def restart_frame_speed(self):
        """Queue the restart of the frame's speed maximum once a step has run (what `end_frame`
        does after its read; Simulation.begin_frame_end queues it behind the batched copy
        instead, so the next frame's substeps may be queued before the checks run)."""
        if self._stats["steps"] > 0:
            wp.launch(_end_frame_speed_max, dim=1, inputs=[self.speed_max], device=self.device)

    def end_frame(self, t: float = float("nan"), host=None, restart: bool = True):
        """Once per frame (host read of two floats and two ints): raise when a source's
        emission did not fit the capacity (sources.check_overflow; t [s] names the time in the
        message); warn once when the substep exceeds the CFL estimate cfl_number 2 r0 / v_max
        of the fastest particle of the frame; then (`restart`) restart the frame's speed
        maximum. host: the words of `frame_check_reads` copied to the host in one batch (else
        read here)."""
        self.sources.check_overflow(self.capacity, t, None if host is None else host["liquid.sources_overflow"])
        if not self._overflow_warned:
            self._check_neighbor_overflow(t, host)
        if self._stats["steps"] == 0:
            return
        sm = self.speed_max.numpy() if host is None else host["liquid.speed_max"]
        vmax = float(max(sm[0], slots_max_np(sm, 1)))
        if restart:
            self.restart_frame_speed()
        p = self.params
        cfl_dt = p.cfl_number * 2.0 * self.r0 / vmax if vmax > 0.0 else float("inf")
        dt = self._last_dt
        if dt > cfl_dt and not self._cfl_warned:
            self._cfl_warned = True
            warnings.warn(
                f"liquid: dt = {dt:.3g} s exceeds the CFL estimate {cfl_dt:.3g} s "
                f"(cfl_number {p.cfl_number} * 2 r0 / v_max, v_max = {vmax:.3g} m/s); "
                "raise substeps", RuntimeWarning, stacklevel=2)

    # ----------------------------------------------------------------------------------
    def compact(self):
        """Remove flagged particles (stable: the survivors keep their order and ids); then,
        every `reorder_interval`-th call (the 1st, (K+1)-th, ...), `reorder_by_cell()`.
        Registered slot arrays (`register_slot_array`) are compacted with the particles.
        Capturable: with K > 1 the schedule runs on the device (`reorder_clock`) and the
        reorder is a `wp.capture_if` conditional node (without conditional nodes it is recorded
        every time with its gathers gated on the device flag); eager CUDA reads the flag
        (4 bytes) once per compaction."""
        d = self.device
        C = self.capacity
        wp.launch(_mark_keep, dim=C, inputs=[self.count, self.remove_flag], outputs=[self._keep], device=d)
        wp.utils.array_scan(self._keep, self._dst, inclusive=False)
        tv, tf = self._tmp_vec, self._tmp_f
        arrays = [self.x, self.v, self.x_old, self.mass, self.radius, self.density, self.drip_age,
                  self.kappa, self.kappa_v, self.ids]
        tmps = [tv[0], tv[1], tv[2], tf[0], tf[1], tf[2], tf[3], tf[4], tf[5], self._tmp_i]
        wp.launch(_scatter_kept, dim=C, inputs=[self._keep, self._dst] + arrays + tmps, device=d)
        wp.launch(_new_count, dim=1, inputs=[self._keep, self._dst, C, self.count, self._old_count], device=d)
        wp.launch(_gather_back, dim=C,
                  inputs=[self.count, self._old_count] + arrays + [self.remove_flag] + tmps, device=d)
        for arr, tmp in self._slot_arrays:  # registered per-slot arrays move with their particles
            wp.launch(_slot_scatter_kept, dim=C, inputs=[self._keep, self._dst, arr, tmp], device=d)
            wp.launch(_slot_copy, dim=C, inputs=[self._one, self.count, tmp, arr], device=d)
        K = self.reorder_interval
        if K == 1:
            self._reorder(self._one)
        elif K > 1:
            # the schedule is decided on the device (the substep may be replayed from a graph)
            wp.launch(_reorder_tick, dim=1, inputs=[K, self.reorder_clock, self._reorder_due], device=d)
            if d.is_cuda and d.is_capturing and not conditional_nodes(d):
                self._reorder(self._reorder_due)  # recorded every time, its gathers gated on the flag
            else:  # a conditional node in a graph; eagerly the flag is read (in place on the CPU)
                wp.capture_if(self._reorder_due, self._reorder, gate=self._one)

    def register_slot_array(self, arr: wp.array):
        """Keep another module's per-slot array (element k belongs to the particle in slot k,
        shape [C], dtype float32, float64, int32 or vec3) aligned with the particles:
        `compact()` and `reorder_by_cell()` move its active elements with theirs (freed slots
        keep stale values: whoever appends a particle writes its element). Register only
        arrays that carry information from one substep to the next (across `compact`):
        arrays rewritten every substep before they are read need nothing. Call at build time
        (a float64 array allocates its scratch here); each costs 2 launches per compaction
        and per reorder."""
        if arr.ndim != 1 or arr.shape[0] != self.capacity:
            raise ValueError(f"register_slot_array: shape [{self.capacity}] expected, got {arr.shape}")
        if arr.dtype not in SLOT_DTYPES:
            raise TypeError(f"register_slot_array: dtype {arr.dtype} not in {SLOT_DTYPES}")
        if any(a is arr for a, _ in self._slot_arrays):
            return
        tmp = self._slot_scratch.get(arr.dtype)
        if tmp is None:
            tmp = self._slot_scratch[arr.dtype] = wp.zeros(self.capacity, dtype=arr.dtype, device=self.device)
        self._slot_arrays.append((arr, tmp))

    def reorder_by_cell(self):
        """Permute the active particles into the Z-order of their grid cells (issue 7).

        Particles close in space get close slots, so the DFSPH neighbour loops (which gather
        x, v, mass, ... of each neighbour j) read nearby memory. The order comes from a
        fresh sort of the current positions (`UniformGrid.sort_spatial` on the fluid grid's
        buffers: 30-bit Morton code of the cell of size h_max, stable radix sort); the
        fluid grid is rebuilt by the next `step` anyway. Every per-particle array that
        carries information to the next step is permuted consistently: x, v, x_old, mass,
        radius, density, drip_age, kappa, kappa_v (warm starts), ids (ids stay with their
        particles), remove_flag, and the registered slot arrays. The rest (support, alpha,
        accel, normal, n_neighbors, neighbour lists) is recomputed by every step before it
        is read. The count does not change.

        Capturable: no host read, no allocation, launches over the capacity that return at
        k >= count[0]; 4 launches (keys, radix sort, gather, copy back) + 2 per registered
        array; about 140 bytes per active particle moved twice plus the sort's keys."""
        self._reorder(self._one)

    def _reorder(self, gate: wp.array):
        """`reorder_by_cell`; the gathers do nothing when gate[0] == 0."""
        d = self.device
        C = self.capacity
        grid = self.fluid_grid
        grid.sort_spatial(self.x, self.count)
        tv, tf = self._tmp_vec, self._tmp_f
        arrays = [self.x, self.v, self.x_old, self.mass, self.radius, self.density, self.drip_age,
                  self.kappa, self.kappa_v, self.ids, self.remove_flag]
        tmps = [tv[0], tv[1], tv[2], tf[0], tf[1], tf[2], tf[3], tf[4], tf[5], self._tmp_i, self._keep]
        wp.launch(_gather_ordered, dim=C, inputs=[gate, self.count, grid.sorted_index] + arrays + tmps, device=d)
        wp.launch(_copy_back_ordered, dim=C, inputs=[gate, self.count] + tmps + arrays, device=d)
        for arr, tmp in self._slot_arrays:
            wp.launch(_slot_gather, dim=C, inputs=[gate, self.count, grid.sorted_index, arr, tmp], device=d)
            wp.launch(_slot_copy, dim=C, inputs=[gate, self.count, tmp, arr], device=d)

    # ----------------------------------------------------------------------------------
    def active_count(self) -> int:
        """Host read of the active count [count] (synchronises)."""
        return int(self.count.numpy()[0])

    def frame_state(self) -> dict:
        """Host copies of the active particles and the collider vertices (the active count,
        then one wait for all the copies: host_copies.HostStaging)."""
        n = self.active_count()
        if self._staging is None:
            self._staging = HostStaging(self.device)
        return self.frame_state_from(self._staging.fetch(self.frame_state_reads(n)))

    def frame_state_reads(self, n: int | None = None) -> dict:
        """What `frame_state` copies, as (array, count) by name: the first n particles, or with
        n None the whole capacity and the active count (`liquid.count`; for a copy queued
        before the count is known on the host: Simulation.begin_frame_end), then the collider
        vertices (`collider.*`)."""
        C = self.capacity if n is None else int(n)
        out = {"liquid_x": (self.x, C), "liquid_v": (self.v, C), "liquid_radius": (self.radius, C),
               "liquid_mass": (self.mass, C), "liquid_ids": (self.ids, C), "liquid_density": (self.density, C)}
        if n is None:
            out["liquid.count"] = (self.count, 1)
        out.update({"collider." + k: v for k, v in self.colliders.frame_state_reads().items()})
        return out

    _FRAME_ARRAYS = ("liquid_x", "liquid_v", "liquid_radius", "liquid_mass", "liquid_ids", "liquid_density")

    def frame_state_from(self, host: dict) -> dict:
        """`frame_state` from the host copies of `frame_state_reads` (cut to the active count
        where the whole capacity was copied)."""
        n = int(host["liquid.count"][0]) if "liquid.count" in host else None
        h = {k: host[k][:n] if n is not None else host[k] for k in self._FRAME_ARRAYS}
        h["liquid_ids"] = h["liquid_ids"].astype(np.int64)
        h.update(self.colliders.frame_state_from({k[len("collider."):]: v for k, v in host.items()
                                                  if k.startswith("collider.")}))
        return h

    _STATE_ARRAYS = ("x", "v", "mass", "radius", "ids", "density", "drip_age", "kappa", "kappa_v",
                     "remove_flag", "x_old")

    def state_dict(self) -> dict:
        """Everything needed for an identical continuation (active particles only)."""
        n = self.active_count()
        out = {name: getattr(self, name).numpy()[:n].copy() for name in self._STATE_ARRAYS}
        out["count"] = np.array([n], np.int64)
        out["next_id"] = self.next_id.numpy().astype(np.int64)
        out["emitted_mass"] = self.emitted_mass.numpy().astype(np.float64)
        out["emitted_mass_total"] = np.array([self.emitted_mass_total], np.float64)
        out["killed_mass"] = self.killed_mass.numpy().astype(np.float64)
        out["killed_count"] = self.killed_count.numpy().astype(np.int64)
        out["collider_time"] = np.array([np.nan if self.colliders.time is None else self.colliders.time])
        out["reorder_clock"] = self.reorder_clock.numpy().astype(np.int64)
        out.update(self.sources.state_dict())
        return out

    def load_state_dict(self, d: dict):
        n = int(np.asarray(d["count"]).reshape(-1)[0])
        if n > self.capacity:
            raise RuntimeError(f"checkpoint holds {n} particles but liquid.capacity is {self.capacity}")
        dev = self.device
        for name in self._STATE_ARRAYS:
            arr = getattr(self, name)
            if name in ("kappa", "kappa_v", "remove_flag"):
                arr.zero_()
            elif name == "drip_age":
                arr.fill_(-1.0)
            if name not in d or n == 0:
                continue
            src = wp.array(np.asarray(d[name]).astype(arr.numpy().dtype), dtype=arr.dtype, device=dev)
            wp.copy(arr, src, count=n)
        self.count.assign(np.array([n], np.int32))
        self.next_id.assign(np.asarray(d["next_id"]).astype(np.int32).reshape(1))
        self.emitted_mass.assign(np.asarray(d["emitted_mass"], np.float64).reshape(1))
        self.emitted_mass_total = float(np.asarray(d["emitted_mass_total"]).reshape(-1)[0])
        self.killed_mass.assign(np.asarray(d["killed_mass"], np.float64).reshape(1))
        self.killed_count.assign(np.asarray(d["killed_count"]).astype(np.int32).reshape(1))
        ct = float(np.asarray(d.get("collider_time", [np.nan])).reshape(-1)[0])
        if not math.isnan(ct) and self.colliders.animated:
            self.update_colliders(ct)
        self.sources.load_state_dict(d)
        self.reorder_clock.assign(np.asarray(d.get("reorder_clock", [0])).astype(np.int32).reshape(1))
        self._boundary_dirty = True

    def stats(self, host=None) -> dict:
        """Last step's solver statistics: iterations, residuals (fraction of rho0: average
        `*_error`, largest single particle `*_error_max`), max speed [m/s], CFL dt [s],
        neighbour overflow (largest uncapped count, 0 = none). Reads the device (synchronises),
        or with `host` the words of `frame_check_reads` already copied to the host."""
        def word(name, arr):
            return arr.numpy() if host is None else host[name]

        if not self._stats_fresh or host is not None:
            it = word("liquid.solve_iterations", self.solve_iterations)
            res = word("liquid.solve_residual", self.solve_residual)
            vmax = slots_max_np(word("liquid.speed_max", self.speed_max), 1)
            cfl_dt = self.params.cfl_number * 2.0 * self.r0 / vmax if vmax > 0.0 else float("inf")
            self._stats.update(divergence_iterations=int(it[0]), density_iterations=int(it[1]),
                               divergence_error=float(res[0]), divergence_error_max=float(res[1]),
                               density_error=float(res[2]), density_error_max=float(res[3]),
                               max_speed=vmax, cfl_dt=cfl_dt)
            # (host words may be a frame old when the next frame is already queued,
            # Simulation.begin_frame_end: they never mark the device's values read)
            self._stats_fresh = host is None
        s = dict(self._stats)
        s["neighbor_overflow"] = int(max(word("liquid.fluid_overflow", self.fluid_neighbors.overflow)[0],
                                         word("liquid.boundary_overflow", self.boundary_neighbors.overflow)[0]))
        s["count"] = int(word("liquid.count", self.count)[0])
        s["emitted_mass"] = self.emitted_mass_total
        s["killed_mass"] = float(word("liquid.killed_mass", self.killed_mass)[0])
        return s
