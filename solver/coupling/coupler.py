"""The coupler: every exchange between liquid and cloth (issue 4; seed paper by Moon & Kim).

`Coupler(scene, liquid, cloth, device)` owns

* the pore particles (seed 2.1, `pore_particles.py`): boundary particles on the cloth faces
  that follow the nodes by barycentric weights and carry the liquid's forces back to them;
* the porous model (seed 2.3-2.7, eqs 1-9, `porous_moonkim.py`): node saturation, pore flow,
  absorption (particles shrink or are removed), emission (drips appended to the liquid),
  diffusion in n sub-steps; node liquid mass goes to `cloth.node_liquid_mass` (wet weight);
* the liquid-cloth CCD (`liquid_cloth_ccd.py`): no tunnelling;
* the mass ledger (`ledger.py`).

`Simulation.substep` calls, in this order: `update_pore_particles()`, (liquid.step),
`liquid_cloth_ccd(dt)`, `liquid_to_cloth_forces()`, (cloth.step), `porous_step(dt)`,
(liquid.compact); and `check_ledger()` once per frame. With no cloth every method is a cheap
no-op and the ledger is liquid-only (injected vs free vs killed).

The coupler reads the liquid through its documented attributes (`x, v, mass, radius, ids,
density, count, next_id, remove_flag, drip_age, pore_force, set_pore_particles`, optional
`boundary_x`, `boundary_volume`, `emitted_mass`, `killed_mass`) and the cloth through
(`x, v, tri_indices, node_liquid_mass, node_saturation, external_force, cloth_ranges`).
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from ..cloth.constraints import node_corner_csr
from ..cloth.device_loops import run_if
from ..lanes import laned_dim
from ..neighbors import COOP_LANES, LISTED_BLOCKS, UniformGrid, launch_listed_walk, launch_walk, list_near
from ..slots import SLOTS
from ..host_copies import HostStaging
from ..sph.boundary_akinci2012 import BOUNDARY_GAMMA
from . import ledger as _ledger
from . import added_mass as am
from . import porous_moonkim as pm
from .liquid_cloth_ccd import LiquidClothCCD
from .pore_particles import interpolate_pores, pore_akinci_volume, sample_pores, scatter_pore_forces
from ..streams import no_join, run_beside, side_stream

COOP_AUTO = "auto"
"""CouplingParams.cooperative_walks value (the default): on a CUDA device every walk cooperative,
the ones over the liquid particles over those near a pore only (neighbors.list_near); on the
CPU none (a block is one lane there: the same sums bit for bit, only the tile bookkeeping is
added; the impact scene of tests/test_coupling_impact.py in contact took 5.65 s for 8 frames with
every walk cooperative against 5.35 s with none). Until the thirteenth
session the liquid walks were cooperative only where the capacity was at most 8 x the pore
count: a block per liquid slot lost fig3_full 7 ms per frame on lanes walking empty cells far
from the cloth (sixth session); over the listed particles they save fig3_full 10 ms per frame
(attach, share motion and absorption 15.5 -> 5.7 ms, H100, docs/performance.md)."""

__all__ = ["Coupler"]


class Coupler:
    """Pore particles, porous model (seed eqs 1-9), liquid-cloth CCD and the mass ledger."""

    def __init__(self, scene, liquid, cloth, device=None):
        self.scene = scene
        self.liquid = liquid
        self.cloth = cloth
        self.device = wp.get_device(device)
        self._staging = None
        """Pinned host buffers of frame_state (host_copies.HostStaging), made by its first call."""
        self.params = scene.porous
        """PorousParams (seed constants by default)."""
        self.frame_count = 0
        """Frames checked by check_ledger [count]."""
        self.injected_initial = 0.0
        """Liquid pre-loaded into the cloths at build time [kg] (float64 on the host)."""
        self._last_ledger = None
        self._device_ledger = None
        """`ledger.DeviceLedger` of the ledger's sums, made at the first `ledger()`."""
        node_count = int(getattr(cloth, "node_count", 0) or 0) if cloth is not None else 0
        if cloth is not None and node_count == 0 and getattr(cloth, "x", None) is not None:
            node_count = int(cloth.x.shape[0])
        self.has_cloth = bool(scene.cloths) and cloth is not None and node_count > 0
        """False when the scene has no cloth: every method is then a no-op."""
        self.pore_count = 0
        """Number of pore particles P [count]."""
        self.pair_lists = False
        """The diffusion reads the pore pair lists (Verlet lists) instead of walking the grid
        (CouplingParams.pore_pair_lists; set by _build for a scene with cloth)."""
        self.stats = {"ccd_hits": 0, "diffusion_substeps": 0, "drips": 0}
        self.mark = None
        """Optional `mark(stage_name)` called at the end of each sub-stage (benchmark profiling;
        set by Simulation._device_substep)."""
        self.overlap_prep = False
        """(CouplingParams.overlap_cloth_prep, set by _build for a scene with cloth)."""
        self._prep_stream = self._pore_stream = None
        """The overlap's side streams (made by _build with the overlap on a GPU)."""
        if not self.has_cloth:
            return
        with wp.ScopedDevice(self.device):
            self._build(node_count)

    # ==================================================================================
    def _build(self, N: int):
        scene, liquid, cloth, d = self.scene, self.liquid, self.cloth, self.device
        lp = scene.liquid
        self.r0 = float(lp.particle_radius)
        """Nominal liquid particle radius r0 = pore particle radius [m]."""
        self.rho0 = float(lp.rest_density)
        self.m_nominal = float(lp.nominal_mass)
        """Mass of a particle of radius r0 [kg]."""
        self.m_max = float(lp.mass_max_ratio) * self.m_nominal
        """m_f,max: largest SPH particle mass [kg] (seed 2.5-2.6)."""
        self.m_min = float(lp.mass_min_ratio) * self.m_nominal
        """m_f,min: smallest SPH particle mass [kg] (seed 2.5-2.6)."""
        self.h_pore = 4.0 * self.r0
        """Support radius of pore particles h = 4 r0 [m]."""
        r_max = self.r0 * (self.m_max / self.m_nominal) ** (1.0 / 3.0)
        self.cell_size = 0.5 * (4.0 * max(r_max, self.r0) + self.h_pore)
        """Grid cell = largest pair support of the coupler's queries [m]."""
        self.node_count = N

        tri = cloth.tri_indices.numpy().reshape(-1, 3).astype(np.int64)
        ranges = list(getattr(cloth, "cloth_ranges", []) or [])
        if len(ranges) != len(scene.cloths):
            ranges, n0, t0 = [], 0, 0
            for c in scene.cloths:
                nv, nt = len(np.asarray(c.vertices).reshape(-1, 3)), len(np.asarray(c.triangles).reshape(-1, 3))
                ranges.append((c.name, n0, n0 + nv, t0, t0 + nt))
                n0, t0 = n0 + nv, t0 + nt
        self.cloth_ranges = ranges

        # ---- pore particles (seed 2.1): faces, weights, cloth of each ----------------
        faces, barys, pcloth = [], [], []
        for ci, (c, (name, n0, n1, t0, t1)) in enumerate(zip(scene.cloths, ranges)):
            pf, pb = c.pore_face, c.pore_bary
            if pf is None or pb is None or len(pf) == 0:
                pf, pb = sample_pores(c.vertices, c.triangles, 2.0 * self.r0)
            faces.append(np.asarray(pf, np.int64).reshape(-1) + t0)
            barys.append(np.asarray(pb, np.float64).reshape(-1, 3))
            pcloth.append(np.full(len(faces[-1]), ci, np.int64))
        face = np.concatenate(faces)
        bary = np.concatenate(barys)
        bary /= np.maximum(bary.sum(axis=1, keepdims=True), 1e-30)
        bary[:, 2] = 1.0 - bary[:, 0] - bary[:, 1]  # weights sum to 1 in float64 (eq 5 exact)
        pcl = np.concatenate(pcloth)
        P = len(face)
        self.pore_count = P
        pnodes = tri[face].astype(np.int32)
        self.pore_face = wp.array(face.astype(np.int32), dtype=wp.int32, device=d)
        """Global cloth triangle of each pore particle, int32[P]."""
        self.pore_bary = wp.array(bary.astype(np.float32), dtype=wp.vec3, device=d)
        """Barycentric weights w of each pore particle [-], vec3[P]."""
        self.pore_nodes = wp.array(pnodes, dtype=wp.vec3i, device=d)
        """The three cloth nodes of each pore particle's face, vec3i[P]."""
        ps, pe = node_corner_csr(N, pnodes.reshape(-1, 3))
        self.node_pore_start = wp.array(ps, dtype=wp.int32, device=d)
        """CSR offsets of the pore particles of each node, int32[N + 1] (added_mass.node_coupling)."""
        self.node_pore = wp.array(pe, dtype=wp.int32, device=d)
        """Pore particles of each node in increasing order, pore * 3 + corner, int32[3 P]."""
        self.pore_wd = wp.array(bary, dtype=wp.vec3d, device=d)
        """Barycentric weights in float64 (w2 = 1 - w0 - w1) for mass transfers [-], vec3d[P]."""
        self.pore_x = wp.zeros(P, dtype=wp.vec3, device=d)
        """Pore particle positions [m], vec3[P] (handed to the liquid as boundary particles)."""
        self.pore_v = wp.zeros(P, dtype=wp.vec3, device=d)
        """Pore particle velocities [m/s], vec3[P]."""
        wp.launch(interpolate_pores, dim=P, inputs=[cloth.x, cloth.v, self.pore_nodes, self.pore_bary],
                  outputs=[self.pore_x, self.pore_v], device=d)
        self._pore_count_arr = wp.array([P], dtype=wp.int32, device=d)
        self.pore_grid = UniformGrid(P, self.cell_size, device=d, dilate=True)
        """Pore particles by cell; `dilate`: the walks from liquid particles (attach, absorption)
        skip the 27 cells where no pore is near (neighbors.grid_near; the same sums)."""
        self.pore_grid.build(self.pore_x, self._pore_count_arr)
        self._pore_grid_current = False
        """Host flag: the pore grid was built at the pore positions of the coming substep's
        start (by the last porous_step: the cloth does not move between the end of one
        substep and the start of the next, so update_pore_particles computes the same pore
        positions), and (A1) need not build it again. False after a state load or a substep
        without porous_step. It changes what is launched, so the substep recorded in a CUDA
        graph is the steady one (the first substep runs eagerly, after a load too)."""
        self.reuse_pore_grid = True
        """Skip the rebuild that `_pore_grid_current` makes redundant (off: always rebuild)."""
        self.pore_volume = wp.zeros(P, dtype=wp.float32, device=d)
        """Akinci 2012 volume gamma / sum_k W_pk of each pore particle, at rest [m^3], float32[P]
        (gamma = the liquid's BOUNDARY_GAMMA; DFSPH uses these volumes as given)."""
        wp.launch(pore_akinci_volume, dim=P, inputs=[self.pore_x, self.pore_grid.view, self.h_pore, BOUNDARY_GAMMA],
                  outputs=[self.pore_volume], device=d)

        # ---- eq 1: node maximum liquid mass; eq 6: w'_n --------------------------------
        porosity = np.array([float(c.material.porosity) for c in scene.cloths], np.float64)[pcl]
        vol = self.pore_volume.numpy().astype(np.float64)
        cap = (porosity * vol * self.rho0)  # (1 - Phi_i) V_i rho_f^0 [kg]
        node_max = np.zeros(N, np.float64)
        wsum = np.zeros(N, np.float64)
        for k in range(3):
            np.add.at(node_max, pnodes[:, k], bary[:, k] * cap)  # eq 1
            np.add.at(wsum, pnodes[:, k], bary[:, k])  # eq 6
        self.node_max_mass_host = node_max
        self.pore_cap = wp.array(cap.astype(np.float32), dtype=wp.float32, device=d)
        """Pore liquid capacity m_p,cap = (1 - Phi) V rho0 [kg], float32[P] (term of eq 1)."""
        self.node_max_mass = wp.array(node_max, dtype=wp.float64, device=d)
        """m_n,f max (eq 1) [kg], float64[N]."""
        self.node_wsum = wp.array(wsum, dtype=wp.float64, device=d)
        """w'_n = sum of the weights of the pore particles around node n (eq 6) [-], float64[N]."""

        # ---- node liquid mass (float64 master), initial saturation ---------------------
        m0 = np.zeros(N, np.float64)
        for c, (name, n0, n1, t0, t1) in zip(scene.cloths, ranges):
            m0[n0:n1] = float(c.initial_saturation) * node_max[n0:n1]
        self.injected_initial = float(m0.sum())
        self.node_mass = wp.array(m0, dtype=wp.float64, device=d)
        """Liquid mass m_n,f held by each node [kg], float64[N] (master copy)."""
        self.node_snap = wp.array(m0, dtype=wp.float64, device=d)
        self.node_sat = wp.zeros(N, dtype=wp.float32, device=d)
        """Node saturation s_n (eq 2) [-], float32[N]."""
        self.node_excess = wp.zeros(N, dtype=wp.float64, device=d)
        self.pore_sat = wp.zeros(P, dtype=wp.float32, device=d)
        """Pore saturation s_p (eq 3) [-], float32[P]."""
        self.pore_mass = wp.zeros(P, dtype=wp.float64, device=d)
        """Pore liquid mass (eq 7 split of the node masses) [kg], float64[P]."""
        self.pore_pressure = wp.zeros(P, dtype=wp.vec3, device=d)
        """Virtual pore pressure P' (eq 4), vec3[P]."""
        self.pore_flow = wp.zeros(P, dtype=wp.vec3, device=d)
        """Pore flow direction v_p,f (eq 5) [-], vec3[P]."""
        self.pore_pending = wp.zeros(P, dtype=wp.float64, device=d)
        """Hanging-drop mass waiting at each pore until it exceeds m_f,min [kg], float64[P]
        (cloth liquid: counted as absorbed)."""
        self._demand = wp.zeros(P, dtype=wp.float64, device=d)
        self._stats = wp.zeros(4, dtype=wp.float64, device=d)
        """[mass emitted as drips, mass given out by emission, mass passed pore to pore, drips] (float64)."""
        self._absorbed = wp.zeros(1, dtype=wp.float64, device=d)
        """Mass absorbed from liquid particles since the start [kg] (float64[1])."""
        self._write_cloth()

        # ---- liquid-side buffers ----------------------------------------------------
        C = int(liquid.x.shape[0])
        self.capacity = C
        self.x_old = wp.zeros(C, dtype=wp.vec3, device=d)
        """Liquid positions before liquid.step [m], vec3[C] (start of the CCD segments)."""
        self._touched = wp.zeros(C, dtype=wp.int32, device=d)
        self._abs_scale = wp.zeros(C, dtype=wp.float64, device=d)
        """Mass each liquid particle lost to absorption per unit of its pore weights, removed_i /
        sum_j weight_ij (weights in kg/s) [s], float64[C]; 0: no absorption this substep (2.5)."""
        self._absorbed_partial = wp.zeros(64, dtype=wp.float64, device=d)
        """Absorbed mass of this substep, pore j in word j mod 64 [kg], float64[64]."""
        self._count0 = wp.zeros(1, dtype=wp.int32, device=d)
        # liquid.compact() compacts and reorders the particle slots (issue 7); per-slot arrays that
        # carry information across it must be registered (liquid.register_slot_array). None of
        # the coupler's do: x_old and liquid_v_before are rewritten by update_pore_particles,
        # x_attach and liquid_attach by _attach before share_cloth_motion reads them in the same
        # substep, and _touched is zero outside porous_step (resize_touched clears it).
        if getattr(liquid, "drip_age", None) is None:
            liquid.drip_age = wp.full(C, -1.0, dtype=wp.float32, device=d)
        self.liquid_grid = UniformGrid(C, self.cell_size, device=d)
        # pore particles become boundary particles of the liquid (their volumes as given)
        if hasattr(liquid, "set_pore_particles"):
            try:
                liquid.set_pore_particles(self.pore_x, self.pore_v, self.pore_volume, compute_volume=False)
            except TypeError:
                liquid.set_pore_particles(self.pore_x, self.pore_v, self.pore_volume)
        # collider (non-pore) boundary particles for eq 4 and the emission cone: the liquid
        # stores them first in boundary_x (pores follow at offset collider_boundary_count)
        bx = getattr(liquid, "boundary_x", None)
        bvol = getattr(liquid, "boundary_volume", None)
        nb = int(getattr(liquid, "collider_boundary_count", bx.shape[0] if bx is not None else 0) or 0)
        if bx is not None and bvol is not None and nb > 0:
            self._bnd_x, self._bnd_vol = bx, bvol
        else:
            nb = 0
            self._bnd_x = wp.zeros(1, dtype=wp.vec3, device=d)
            self._bnd_vol = wp.zeros(1, dtype=wp.float32, device=d)
        self._bnd_count = wp.array([nb], dtype=wp.int32, device=d)
        self.boundary_grid = UniformGrid(max(1, nb), self.cell_size, device=d)
        self.boundary_grid.build(self._bnd_x, self._bnd_count)
        colliders = getattr(liquid, "colliders", None)
        self._bnd_static = nb == 0 or (colliders is not None and not getattr(colliders, "animated", True))

        g = np.asarray(scene.gravity, np.float64)
        gl = float(np.linalg.norm(g))
        self.gravity = wp.vec3(*[float(a) for a in g])
        self.gdir = wp.vec3(*[float(a) for a in (g / gl if gl > 0 else g)])

        # ---- diffusion sub-steps: bound of the outflow rate at rest (seed 2.7) ----------
        self._diffusion_rate_bound = self._estimate_diffusion_rate()

        # ---- CCD --------------------------------------------------------------------
        cp = getattr(scene, "coupling", None)
        sub_dt = float(scene.frame_dt) / max(int(scene.substeps), 1)
        self.sub_dt = sub_dt
        """Substep dt = frame_dt / substeps [s]."""
        self.ccd = LiquidClothCCD(cloth.tri_indices, cloth.x, self.r0, d,
                                  inv_dt=(1.0 / sub_dt) if bool(getattr(cp, "ccd_impulse", True)) else 0.0)

        self.concurrent_cloth = bool(getattr(cp, "concurrent_cloth", False))
        """The cloth steps beside the liquid (CouplingParams.concurrent_cloth): the liquid's
        forces of the previous substep, the attachment at the start of the substep, CCD pass 1
        against a copy of the cloth at the start (Simulation._device_substep)."""
        if self.concurrent_cloth:
            self.ccd.enable_concurrent(cloth)
        self.predict_liquid_force = self.concurrent_cloth and bool(getattr(cp, "added_mass", True))
        """(A5) of added_mass.py: with the concurrent cloth (and the attachment), the cloth's
        liquid force is the last substep's corrected by a prediction from the attached liquid."""
        self.pore_momentum = wp.zeros(P if self.predict_liquid_force else 1, dtype=wp.vec3, device=d)
        """(A5) the attached liquid's momentum toward each pore particle [kg m/s], vec3[P]."""
        self.node_force_predicted = wp.zeros(N if self.predict_liquid_force else 1, dtype=wp.vec3, device=d)
        """(A5) the predicted liquid force of the last substep per node [N], vec3[N] (state)."""

        # ---- added-mass stabilisation (added_mass.py) ----------------------------------
        cp = getattr(scene, "coupling", None)
        self.added_mass = bool(getattr(cp, "added_mass", True))
        """Added-mass stabilisation on (compound node + attached liquid, added_mass.py)."""
        coop = getattr(cp, "cooperative_walks", COOP_AUTO)
        if not (isinstance(coop, bool) or coop == COOP_AUTO):
            raise ValueError(f"coupling.cooperative_walks must be true, false or 'auto', got {coop!r}")
        auto = coop == COOP_AUTO and wp.get_device(d).is_cuda  # (on the CPU a block is one lane:
        # the same sums as one thread per query, bit for bit, but the tile machinery costs time)
        self.coop_pores = coop is True or auto
        """The per-pore walks (attached mass, pore flow, pore absorption, diffusion demand and
        exchange) run as *_coop kernels (CouplingParams.cooperative_walks; neighbors.launch_walk):
        with `true`, or `auto` on a CUDA device."""
        wl = int(getattr(cp, "pore_walk_lanes", 0))
        if wl not in (0, 1, 2, 4, 8, 16, 32):
            raise ValueError(f"coupling.pore_walk_lanes must be 0, 1, 2, 4, 8, 16 or 32, got {wl!r}")
        self.pore_walk_lanes = wl if wp.get_device(d).is_cuda else (1 if wl else 0)
        """With the cooperative per-pore walks: 0 = one block of COOP_LANES lanes per pore
        (wp.launch_tiled, the lanes summed by wp.tile_sum); n > 0 = the *_laned kernels, n
        lanes of a warp per pore summed by warp shuffles (solver/lanes.py), 8 pores per block
        of 256 instead of one per block (CouplingParams.pore_walk_lanes; 1 on the CPU)."""
        ll = int(getattr(cp, "liquid_walk_lanes", 0))
        if ll not in (0, 1, 2, 4, 8, 16, 32):
            raise ValueError(f"coupling.liquid_walk_lanes must be 0, 1, 2, 4, 8, 16 or 32, got {ll!r}")
        self.liquid_walk_lanes = ll if wp.get_device(d).is_cuda else (1 if ll else 0)
        """With the cooperative liquid walks: 0 = one block of COOP_LANES lanes per listed
        particle (wp.launch_tiled); n > 0 = the *_laned kernels, n lanes of a warp per listed
        particle (CouplingParams.liquid_walk_lanes; 1 on the CPU)."""
        self.coop_liquid = coop is True or auto
        """The per-liquid-particle walks (attach, share motion, absorption) run as *_coop kernels
        over the particles near a pore (`_near_walk`): with `true`, or `auto` on a CUDA device."""
        # ---- pore pair lists of the diffusion (CouplingParams.pore_pair_lists) -----------
        self.pair_lists = bool(getattr(cp, "pore_pair_lists", False)) and P > 1
        skin = float(getattr(cp, "pore_pair_skin", 0.25))
        if not skin > 0.0:
            raise ValueError(f"coupling.pore_pair_skin must be > 0, got {skin}")
        self.pair_radius = self.h_pore * (1.0 + skin)
        """Pores closer than this are listed, h (1 + skin) [m]."""
        self.pair_half_skin = 0.5 * skin * self.h_pore
        """A pore that moved farther than this since the build makes the lists stale [m]."""
        self.pair_reach = int(math.ceil(self.pair_radius / self.cell_size - 1.0e-6))
        """Grid cells walked on each side by the build [count]."""
        self.pair_cap = int(getattr(cp, "max_pore_pairs", 64))
        """Partners per pore in the lists [count] (coupling.max_pore_pairs)."""
        n_list = P if self.pair_lists else 1
        self.pair_count = wp.zeros(n_list, dtype=wp.int32, device=d)
        """Uncapped number of listed partners of each pore at the last build [count], int32[P]."""
        self.pairs = wp.zeros(n_list * (self.pair_cap if self.pair_lists else 1), dtype=wp.int32, device=d)
        """Listed partners, ascending: the k-th of pore p is pairs[k * P + p], int32[cap P]."""
        self.pair_x_ref = wp.zeros(n_list, dtype=wp.vec3, device=d)
        """Pore positions at the last build [m], vec3[P]."""
        self.pair_need = wp.ones(1, dtype=wp.int32, device=d)
        """1: the lists must be rebuilt before the next diffusion (device flag), int32[1]."""
        self.diffusion_interval = int(getattr(self.params, "diffusion_interval", 1))
        """Substeps per diffusion step (PorousParams.diffusion_interval) [count]."""
        if self.diffusion_interval < 1:
            raise ValueError(f"porous.diffusion_interval must be >= 1, got {self.diffusion_interval}")
        self.diffusion_clock = wp.zeros(1, dtype=wp.int32, device=d)
        """Substeps since the last diffusion step [count], shape [1], int32 (diffusion_tick;
        saved with the shot state, so a resumed shot diffuses in the same substeps)."""
        self.diffusion_active = wp.ones(1, dtype=wp.int32, device=d)
        """1 in a substep that runs the diffusion (every diffusion_interval-th), else 0 [-],
        shape [1], int32: the condition of its conditional graph node, and the early exit of its
        kernels on eager launches (device_loops.py). Always 1 with diffusion_interval 1."""
        wanted = getattr(self.params, "concurrent_diffusion", None)
        if wanted is None:  # (the default: on, unless the pore pair lists)
            wanted = not self.pair_lists
        self.concurrent_diffusion = bool(wanted) and bool(self.params.enabled) and float(self.params.k_d) > 0.0
        """Each substep's diffusion runs at the start of the next one, beside the liquid step
        (PorousParams.concurrent_diffusion; `fork_diffusion`, `flush_diffusion`)."""
        if self.concurrent_diffusion and self.pair_lists:
            raise ValueError("porous.concurrent_diffusion needs coupling.pore_pair_lists: false (the lists' "
                             "conditional rebuild cannot run on a second stream)")
        self._diffusion_stream = side_stream(d, self.concurrent_diffusion)
        """The concurrent diffusion's CUDA stream (made here, never in the step), else None."""
        self.diffusion_x = wp.clone(self.pore_x) if self.concurrent_diffusion else None
        """Concurrent diffusion: the pore positions of the substep whose diffusion is pending
        (the next substep places the pores again while it runs) [m], vec3[P]; else None."""
        if self.concurrent_diffusion:
            self.diffusion_active.zero_()  # (1 = a diffusion is pending: set by porous_step)
        self._diffusion_dt = self.sub_dt
        """Concurrent diffusion: the substep [s] of the porous_step that armed the pending one."""
        self.pair_builds = wp.zeros(1, dtype=wp.int32, device=d)
        """Builds of the lists since the start [count], int32[1]."""
        self.pair_overflow = wp.zeros(1, dtype=wp.int32, device=d)
        """Largest partner count of a pore whose list overflowed (0: none) [count], int32[1]."""
        self.attach_depth = float(getattr(cp, "attach_depth", 2.0))
        """Liquid within attach_depth x r0 of the cloth is fully attached (A1) [-]."""
        self.s_ref = am.reference_attachment(self.r0, self.h_pore, self.attach_depth, BOUNDARY_GAMMA)
        """S_ref of (A1) [-]."""
        self.near_count = wp.zeros(1, dtype=wp.int32, device=d)
        """Liquid particles in `near_list` [count], int32[1]."""
        self.near_list = wp.zeros(C, dtype=wp.int32, device=d)
        """Liquid particles whose 27 cells may hold a pore particle (neighbors.list_near), the
        queries of the cooperative liquid walks, int32[C] (the first near_count[0])."""
        self.liquid_attach = wp.zeros(C, dtype=wp.float32, device=d)
        """att_i = phi_i / S_i of (A1) per liquid particle [-], float32[C] (0 = not attached)."""
        self.x_attach = wp.zeros(C, dtype=wp.vec3, device=d)
        """Liquid positions at which the attachment weights were taken [m], vec3[C]."""
        self.pore_dv = wp.zeros(P, dtype=wp.vec3, device=d)
        """Velocity change (A3) the liquid attached to each pore particle takes per unit weight
        [m/s], vec3[P]."""
        self.pore_added_mass = wp.zeros(P, dtype=wp.float32, device=d)
        """Attached liquid mass m_a,p of each pore particle (A2) [kg], float32[P]."""
        self.cloth_v_before = wp.zeros(N, dtype=wp.vec3, device=d)
        """Cloth node velocities before cloth.step [m/s], vec3[N] (for A3)."""
        self.liquid_v_before = wp.zeros(C, dtype=wp.vec3, device=d)
        """Liquid velocities before liquid.step [m/s], vec3[C] (v_ref of A4)."""
        self.v_attached_max = wp.zeros(int(SLOTS), dtype=wp.float32, device=d)
        """Largest speed of an attached particle before the liquid step [m/s], float32[SLOTS] (spread
        over SLOTS words, solver/slots.py: the maximum is the largest of them)."""
        self.node_share_ratio = wp.ones(N, dtype=wp.float32, device=d)
        """m_a(A4) / m_a(A2) of each node [-], float32[N]."""
        self.compliant_pores = (bool(getattr(cp, "compliant_pores", True)) and bool(getattr(cp, "added_mass", True))
                                and hasattr(liquid, "boundary_response")
                                and getattr(cloth, "node_added_mass", None) is not None)
        """(A6, CouplingParams.compliant_pores): the pores yield inside the liquid's pressure
        iterations (`_pressure_yield`, the liquid's `boundary_response`)."""
        self._yield = None
        """(A6) (dt, the kernel's YieldView) of `_yield_view`, made at the first pressure increment."""
        self.yield_inertia = wp.zeros(N if self.compliant_pores else 1, dtype=wp.vec2, device=d)
        """(A6) the compounds' inertia (m_k + m_a,k, m_k + tau m_a,k) for the next liquid step's
        yields [kg], vec2[N] (added_mass.node_yield_inertia, after each attachment: made from
        the masses of that substep's cloth step, so the liquid step reads nothing that the
        concurrent diffusion writes beside it)."""
        if self.compliant_pores:
            liquid.boundary_response = self._pressure_yield
        self.overlap_prep = (bool(getattr(cp, "overlap_cloth_prep", True)) and self.has_cloth
                             and not self.concurrent_cloth)
        """(CouplingParams.overlap_cloth_prep) the CCD meshes (and the cloth's bond search,
        Simulation._beside_liquid_parts) are made beside the liquid work on `_prep_stream`."""
        self._prep_stream = side_stream(d, self.overlap_prep)
        """The overlapped preparation's CUDA stream (made here, never in the step), else None."""
        beside = self._prep_stream is not None
        self._pore_stream = side_stream(d, self.overlap_prep) if beside else None
        """(overlap_cloth_prep) the stream on which porous_step places the pores at the moved
        cloth and sorts them into `pore_grid`, beside (A3)'s share and CCD pass 2, else None."""
        self.attach_grid = UniformGrid(P, self.cell_size, device=d, dilate=True) if beside else self.pore_grid
        """The pore particles by cell for (A1)'s attachment and (A3)'s share, which read the
        pores where the substep started. With the overlap on a GPU a grid of its own, sorted
        beside the liquid step (`prepare_attach_grid`), so that porous_step can sort the moved
        pores into `pore_grid` while the share still walks these; otherwise `pore_grid` itself."""
        self.attach_x = wp.zeros(P, dtype=wp.vec3, device=d) if beside else self.pore_x
        """Pore positions of `attach_grid` [m], vec3[P]: those of the substep's start (the
        values update_pore_particles computes into pore_x); `pore_x` itself without the overlap."""
        self._attach_v = wp.zeros(P, dtype=wp.vec3, device=d) if beside else None
        """Scratch for the pore velocities interpolated with `attach_x` [m/s], vec3[P] (unread)."""
        self.share_clamped = wp.zeros(1, dtype=wp.int32, device=d)
        """Liquid particles whose (A3) velocity change hit the guard dv_max since the start [count]."""
        self.g_dt = float(np.linalg.norm(np.asarray(scene.gravity, np.float64))) * sub_dt
        """|g| dt [m/s]."""
        self._attached = False
        if self.has_cloth:
            with wp.ScopedDevice(d):
                self.update_yield_inertia()  # (the first liquid step's: no liquid attached yet)

    def _estimate_diffusion_rate(self) -> float:
        """max_p sum_j h^2 V lapW at rest, neighbours at half distance (for n of 2.7)."""
        if self.pore_count < 2:
            return 0.0
        out = wp.zeros(self.pore_count, dtype=wp.float32, device=self.device)
        wp.launch(pm.diffusion_rate_bound, dim=self.pore_count, device=self.device,
                  inputs=[self.pore_x, self.pore_volume, self.pore_grid.view, self.h_pore], outputs=[out])
        return float(out.numpy().max())

    # ==================================================================================
    def _write_cloth(self):
        """Wet weight and saturation of the cloth nodes, one gather over the nodes."""
        wp.launch(pm.write_cloth_wetness, dim=self.node_count, device=self.device,
                  inputs=[self.node_mass, self.node_max_mass, self.pore_pending, self.pore_bary, self.node_pore_start,
                          self.node_pore],
                  outputs=[self.cloth.node_liquid_mass, self.cloth.node_saturation])

    def _near_walk(self, kernel, coop_kernel, inputs, outputs, zero, x=None, laned_kernel=None, grid=None):
        """A grid walk over the liquid particles from a pore grid (attach, share motion:
        `attach_grid`; absorption: `pore_grid`, the default `grid`). One thread per particle
        (dim = capacity), or with `coop_liquid` a block of lanes per particle over the particles
        near a pore only: with `x` (their positions) the list is made first (neighbors.list_near,
        from `grid`; else the last list is walked), and `zero`, the walk's per-particle output,
        is zeroed, which is what the one-thread walk writes for every particle off the list."""
        grid = self.pore_grid if grid is None else grid
        if not self.coop_liquid:
            launch_walk(kernel, coop_kernel, self.capacity, list(inputs) + list(outputs), False, self.device)
            return
        if x is not None:
            self.near_count.zero_()
            wp.launch(list_near, dim=self.capacity, device=self.device,
                      inputs=[self.liquid.count, x, grid.view], outputs=[self.near_count, self.near_list])
        if zero is not None:
            zero.zero_()
        if self.liquid_walk_lanes > 0 and laned_kernel is not None:
            L = self.liquid_walk_lanes
            threads = max(1, min(self.capacity, LISTED_BLOCKS)) * COOP_LANES  # (as many as the tiled walk's)
            wp.launch(laned_kernel, dim=threads, device=self.device,
                      inputs=list(inputs) + list(outputs) + [self.near_count, self.near_list, threads // L, L])
            return
        launch_listed_walk(coop_kernel, self.capacity, list(inputs) + list(outputs), self.near_count, self.near_list,
                           self.device)

    def _pore_walk(self, kernel, coop_kernel, inputs, outputs=(), laned_kernel=None):
        """A grid walk over the pore particles (dim = pore count), cooperative as
        coupling.cooperative_walks decides for them (`coop_pores`; neighbors.launch_walk), and
        with coupling.pore_walk_lanes > 0 as `laned_kernel` (lanes of a warp per pore)."""
        if self.coop_pores and self.pore_walk_lanes > 0 and laned_kernel is not None:
            L, P = self.pore_walk_lanes, self.pore_count
            wp.launch(laned_kernel, dim=laned_dim(P, L), device=self.device,
                      inputs=list(inputs) + [P, L] + list(outputs))
            return
        launch_walk(kernel, coop_kernel, self.pore_count, list(inputs) + list(outputs), self.coop_pores, self.device)

    def _build_pairs(self):
        """Rebuild the pore pair lists where pair_need[0] != 0 (kernels that return at once
        otherwise: the body of a device-side branch, device_loops.run_if), then clear it."""
        d = self.device
        wp.launch(pm.build_pore_pairs, dim=self.pore_count, device=d,
                  inputs=[self.pore_x, self.pore_grid.view, self.pair_radius, self.pair_reach, self.pair_cap,
                          self.pore_count, self.pair_need],
                  outputs=[self.pair_count, self.pairs, self.pair_x_ref, self.pair_overflow])
        wp.launch(pm.pore_pairs_built, dim=1, device=d, inputs=[self.pair_need, self.pair_builds])

    def pair_stats(self) -> dict:
        """Builds of the pore pair lists since the start and the largest overflowing partner
        count (reads the device; never inside a substep); {} without the lists."""
        if not self.pair_lists:
            return {}
        return {"pore_pair_builds": int(self.pair_builds.numpy()[0]),
                "pore_pair_overflow": int(self.pair_overflow.numpy()[0])}

    def _mark(self, name: str):
        if self.mark is not None:
            self.mark(name)

    def _liquid_grid_build(self):
        self.liquid_grid.build(self.liquid.x, self.liquid.count)

    # ------------------------------------------------------------------ substep hooks
    def update_pore_particles(self):
        """Pore particles follow the cloth nodes (seed 2.1); remember liquid x for the CCD."""
        if not self.has_cloth:
            return
        d = self.device
        wp.launch(interpolate_pores, dim=self.pore_count, device=d,
                  inputs=[self.cloth.x, self.cloth.v, self.pore_nodes, self.pore_bary],
                  outputs=[self.pore_x, self.pore_v])
        wp.copy(self.x_old, self.liquid.x)
        if self.added_mass:
            wp.copy(self.liquid_v_before, self.liquid.v)
        if self.concurrent_cloth:
            self.ccd.snapshot(self.cloth)  # the cloth as the liquid sees it, before it steps

    def liquid_cloth_ccd(self, dt: float, prepared: bool = False):
        """Swept liquid segments against the moving cloth: no tunnelling (issue 4 item 8).
        With the concurrent cloth, against the cloth's copy of `update_pore_particles`."""
        if not self.has_cloth:
            return
        self.ccd.before_cloth(self.liquid, self.x_old, self.cloth, concurrent=self.concurrent_cloth,
                              prepared=prepared)

    def prepare_ccd_pass1(self):
        """CCD pass 1's mesh of the cloth as it stands (LiquidClothCCD.prepare_before), ahead
        of `liquid_cloth_ccd(dt, prepared=True)` (beside the liquid step: coupling.overlap_cloth_prep)."""
        if self.has_cloth:
            self.ccd.prepare_before(self.cloth)

    def prepare_attach_grid(self):
        """`attach_grid` at the pores of the cloth as it stands (the substep's start), ahead of
        `liquid_to_cloth_forces(grid_ready=True)`: beside the liquid step with the overlap
        (Simulation._beside_liquid_parts), in line in `_attach` otherwise. Nothing without its
        own grid (no overlap: `_attach` reuses or builds `pore_grid`)."""
        if not self.has_cloth or self.attach_grid is self.pore_grid:
            return
        wp.launch(interpolate_pores, dim=self.pore_count, device=self.device,
                  inputs=[self.cloth.x, self.cloth.v, self.pore_nodes, self.pore_bary],
                  outputs=[self.attach_x, self._attach_v])
        self.attach_grid.build(self.attach_x, self._pore_count_arr)

    def join_concurrent_cloth(self):
        """After the concurrent cloth and liquid steps: the momentum CCD pass 1 took from the
        liquid goes to the cloth's next step (as pass 2's always does)."""
        if self.has_cloth and self.concurrent_cloth:
            self.ccd.land_pending(self.cloth)

    def liquid_to_cloth_forces(self, grid_ready: bool = False):
        """liquid.pore_force -> cloth.external_force by the weights w (two-way coupling); with
        the added mass on, gathered per node together with (A2, A4) by `_attach`. `grid_ready`:
        `prepare_attach_grid` has run for this substep (beside the liquid step)."""
        if not self.has_cloth:
            return
        pf = getattr(self.liquid, "pore_force", None)
        if pf is None or pf.shape[0] != self.pore_count:
            return
        cl = self.cloth
        self._attached = False
        if (self.added_mass and getattr(cl, "node_added_mass", None) is not None
                and getattr(cl, "node_added_normal", None) is not None):
            self._attach(pf, grid_ready)
        else:
            wp.launch(scatter_pore_forces, dim=self.pore_count, device=self.device,
                      inputs=[pf, self.pore_nodes, self.pore_bary], outputs=[cl.external_force])

    def _attach(self, pore_force, grid_ready: bool = False):
        """(A1-A2) of added_mass.py: attached liquid per pore particle (the walks), then per node
        in one gather (added_mass.node_coupling): the liquid's forces `pore_force` on the
        pores to cloth.external_force, the attached mass (A2) and (A4) to
        cloth.node_added_mass (PD inertia only), the node normals, and the cloth velocities
        remembered for (A3)."""
        cl, liq, d = self.cloth, self.liquid, self.device
        added = cl.node_added_mass
        if self.attach_grid is not self.pore_grid:  # (its own grid: overlap_cloth_prep on a GPU)
            if not grid_ready:
                self.prepare_attach_grid()
        elif not (self.reuse_pore_grid and self._pore_grid_current):
            self.pore_grid.build(self.pore_x, self._pore_count_arr)
        self._pore_grid_current = False  # the cloth moves next
        self._liquid_grid_build()  # (A2) gathers over the liquid at these positions
        self._mark("coupling_pore_grid")
        wp.copy(self.x_attach, liq.x)
        self.v_attached_max.zero_()
        self._near_walk(am.attach_liquid, am.attach_liquid_coop,
                        inputs=[liq.count, liq.x, liq.radius, liq.remove_flag, self.attach_grid.view, self.attach_x,
                                self.pore_volume, self.h_pore, self.s_ref, self.liquid_v_before],
                        outputs=[self.liquid_attach, self.v_attached_max], zero=self.liquid_attach, x=liq.x,
                        laned_kernel=am.attach_liquid_laned, grid=self.attach_grid)
        # (A5): (A2) and the predictor in one walk (one lane per pore with the tiled pore walks)
        if self.predict_liquid_force:
            L = self.pore_walk_lanes if (self.coop_pores and self.pore_walk_lanes > 0) else 1
            P = self.pore_count
            wp.launch(am.pore_attached_mass_approach_laned, dim=laned_dim(P, L), device=d,
                      inputs=[self.pore_x, self.pore_v, self.pore_volume, self.h_pore, self.liquid_grid.view,
                              liq.count, liq.x, liq.v, liq.mass, liq.radius, self.liquid_attach, P, L],
                      outputs=[self.pore_added_mass, self.pore_momentum])
        else:
            self._pore_walk(am.pore_attached_mass, am.pore_attached_mass_coop,
                            inputs=[self.pore_x, self.pore_volume, self.h_pore, self.liquid_grid.view, liq.count,
                                    liq.x, liq.mass, liq.radius, self.liquid_attach],
                            outputs=[self.pore_added_mass], laned_kernel=am.pore_attached_mass_laned)
        self._mark("coupling_attach")
        wp.launch(am.node_coupling, dim=self.node_count, device=d,
                  inputs=[pore_force, self.pore_added_mass, self.pore_bary, self.node_pore_start, self.node_pore,
                          cl.x, cl.v, cl.tri_indices, cl.pd.node_tri_start, cl.pd.node_tri, cl.node_solid_mass,
                          cl.node_liquid_mass, self.v_attached_max, self.g_dt, self.sub_dt,
                          float(getattr(cl, "added_mass_tangential", 1.0))],
                  outputs=[cl.external_force, added, cl.node_added_normal, self.node_share_ratio,
                           self.cloth_v_before])
        if self.predict_liquid_force:  # (A5): the liquid's force of this substep, predicted
            wp.launch(am.node_predicted_force, dim=self.node_count, device=d,
                      inputs=[self.pore_momentum, self.pore_bary, self.node_pore_start, self.node_pore,
                              1.0 / self.sub_dt],
                      outputs=[cl.external_force, self.node_force_predicted])
        self.update_yield_inertia()
        self._attached = True

    def update_yield_inertia(self):
        """(A6) the compounds' inertia for the next liquid step's yields, from this
        attachment's (A2) and the cloth's masses now (`yield_inertia`)."""
        if self.compliant_pores:
            wp.launch(am.node_yield_inertia, dim=self.node_count, device=self.device,
                      inputs=[self._yield_view(self.sub_dt)], outputs=[self.yield_inertia])

    def _yield_view(self, dt: float):
        """The YieldView of (A6): arrays the liquid, cloth and coupler allocate once, and dt."""
        if self._yield is not None and self._yield[0] == float(dt):
            return self._yield[1]
        liq, cl = self.liquid, self.cloth
        Y = am.YieldView()
        Y.boundary_force, Y.boundary_force_fixed = liq.boundary_force, liq.boundary_force_fixed
        Y.fixed = 1 if liq.fixed_reactions else 0
        Y.offset = int(liq.collider_boundary_count)
        Y.pore_added, Y.pore_w = self.pore_added_mass, self.pore_bary
        Y.node_pore_start, Y.node_pore = self.node_pore_start, self.node_pore
        Y.m_solid, Y.m_liquid, Y.normal = cl.node_solid_mass, cl.node_liquid_mass, cl.node_added_normal
        Y.inv_mass_scale = cl.node_inv_mass_scale
        Y.tau = float(getattr(cl, "added_mass_tangential", 1.0))
        Y.dt = float(dt)
        Y.inertia = self.yield_inertia
        self._yield = (float(dt), Y)
        return Y

    def _pressure_yield(self, dt: float, live: wp.array | None = None):
        """(A6) after a pressure increment of the liquid: the pores' boundary velocities from
        their nodes' compound response to the reactions so far (one launch); with `live`, after
        a gated iteration of an unrolled loop (LiquidParams.solve_unroll): nothing when
        live[0] == 0."""
        if live is not None:
            wp.launch(am.pore_pressure_yield_gated, dim=self.pore_count, device=self.device,
                      inputs=[self._yield_view(dt), self.pore_nodes, self.pore_v, live],
                      outputs=[self.liquid.boundary_v])
            return
        wp.launch(am.pore_pressure_yield, dim=self.pore_count, device=self.device,
                  inputs=[self._yield_view(dt), self.pore_nodes, self.pore_v], outputs=[self.liquid.boundary_v])

    def share_cloth_motion(self, dt: float):
        """(A3) of added_mass.py, after cloth.step: the attached liquid takes the velocity change
        of the cloth it is attached to (total momentum of liquid + cloth conserved)."""
        if not self.has_cloth or not self._attached:
            return
        liq, cl, d = self.liquid, self.cloth, self.device
        wp.launch(am.pore_velocity_change, dim=self.pore_count, device=d,
                  inputs=[self.pore_nodes, self.pore_bary, cl.v, self.cloth_v_before, cl.node_added_normal,
                          self.node_share_ratio, float(getattr(cl, "added_mass_tangential", 1.0))],
                  outputs=[self.pore_dv])
        self._near_walk(am.share_motion, am.share_motion_coop,  # (the list of the attach: same x, same grid)
                        inputs=[liq.count, self.x_attach, self.liquid_attach, liq.radius, self.attach_grid.view,
                                self.attach_x, self.pore_volume, self.pore_dv, self.h_pore, self.v_attached_max,
                                self.g_dt, am.SHARE_GUARD, float(dt)],
                        outputs=[liq.x, liq.v, self.share_clamped], zero=None,
                        laned_kernel=am.share_motion_laned)
        self._attached = False

    def diffusion_substeps(self, dt: float) -> int:
        """n of seed 2.7: sub-steps of dt / n so that no pore gives more than half its mass."""
        p = self.params
        if p.diffusion_substeps and p.diffusion_substeps > 0:
            return int(p.diffusion_substeps)
        smax = max(float(p.s_max), 1.0, max(float(c.initial_saturation) for c in self.scene.cloths))
        rate = dt * float(p.k_d) * self._diffusion_rate_bound * (smax + abs(float(p.eta_d)))
        return int(max(1, math.ceil(rate / 0.5)))

    def porous_step(self, dt: float, prep_beside: bool = False):
        """Seed 2.3-2.7: saturation (1-3), pore flow (4-5), absorption (2.5), emission (6-7),
        diffusion (8-9) in n sub-steps; then the wet weight goes to the cloth. `prep_beside`
        (coupling.overlap_cloth_prep, with its side streams): CCD pass 2's mesh and the pores at
        the moved cloth (sorted into pore_grid) are made on them beside (A3)'s share."""
        if not self.has_cloth:
            return
        p = self.params
        liq, cl, d = self.liquid, self.cloth, self.device
        P, N, C = self.pore_count, self.node_count, self.capacity
        # added mass (A3): the liquid attached to the cloth shares its velocity change; CCD pass
        # 2 then maps each particle from where it was relative to the cloth before its step:
        # x_attach, where _attach found the liquid (nothing moved it since), else a copy
        # (concurrent cloth: _attach ran before the liquid step, so x_attach is where the
        # liquid started; the segment starts are where the liquid step and pass 1 left it)
        start = self.x_attach if (self._attached and not self.concurrent_cloth) else self.x_old
        if start is self.x_old:
            wp.copy(self.x_old, liq.x)
        # (coupling.overlap_cloth_prep: beside the share and CCD pass 2, which read neither, the
        # pores at the moved cloth sorted into pore_grid on one stream (the share walks
        # attach_grid / attach_x), CCD pass 2's mesh of the moved cloth on another)
        prepared = bool(prep_beside and self._pore_stream is not None)  # (made with _prep_stream)
        join_pores = run_beside(self._pore_stream, d, lambda: self._place_pores(p.enabled)) if prepared else no_join
        join = run_beside(self._prep_stream, d, lambda: self.ccd.prepare_after(cl)) if prepared else no_join
        self.share_cloth_motion(dt)
        join()
        self._mark("porous_share_motion")
        # CCD pass 2: the cloth has moved, particles near it are carried along (no tunnelling)
        self.ccd.after_cloth(liq, start, cl, start_given=True, prepared=prepared)
        self._mark("porous_ccd_pass2")
        # pore particles at the cloth's new positions
        if prepared:
            join_pores()
        else:
            self._place_pores(p.enabled)
        if not p.enabled:
            return
        self._pore_grid_current = True  # also where the next substep's pores start
        self._liquid_grid_build()
        if not self._bnd_static:
            self.boundary_grid.build(self._bnd_x, self._bnd_count)
        self._mark("porous_grids")
        # eqs 2-3
        wp.launch(pm.node_saturation, dim=N, device=d, inputs=[self.node_mass, self.node_max_mass],
                  outputs=[self.node_sat, self.node_snap])
        wp.launch(pm.pore_saturation, dim=P, device=d,
                  inputs=[self.pore_nodes, self.pore_wd, self.node_sat, self.node_snap, self.node_wsum],
                  outputs=[self.pore_sat, self.pore_mass])
        # eqs 4-5
        self._pore_walk(pm.pore_flow, pm.pore_flow_coop,
                        inputs=[self.pore_x, self.h_pore, self.liquid_grid.view, liq.count, liq.x, liq.mass,
                                liq.density, liq.radius, liq.remove_flag, self.boundary_grid.view, self._bnd_count,
                                self._bnd_x, self._bnd_vol, self.rho0, float(p.k_p), self.gravity, float(p.epsilon)],
                        outputs=[self.pore_pressure, self.pore_flow], laned_kernel=pm.pore_flow_laned)
        self._mark("porous_flow")
        # 2.5 absorption (eq 4 of the section, eq 5)
        if p.k_a > 0.0:
            # per particle: how much it loses; per pore: its share, to the nodes; the new radii
            self._near_walk(pm.absorb_liquid, pm.absorb_liquid_coop,
                            inputs=[liq.count, liq.x, liq.mass, liq.radius, liq.remove_flag, self.pore_grid.view,
                                    self.pore_x, self.pore_volume, self.pore_sat, self.pore_flow, self.pore_cap,
                                    float(p.k_a), float(p.s_max), self.h_pore, self.m_min, float(dt)],
                            outputs=[self._abs_scale], zero=self._abs_scale, x=liq.x,
                            laned_kernel=pm.absorb_liquid_laned)
            self._pore_walk(pm.pore_absorb, pm.pore_absorb_coop,
                            inputs=[self.pore_x, self.pore_volume, self.pore_sat, self.pore_flow, self.pore_cap,
                                    self.pore_nodes, self.pore_wd, self.h_pore, float(p.k_a), float(p.s_max),
                                    self.liquid_grid.view, liq.count, liq.x, liq.radius, self._abs_scale],
                            outputs=[self.node_mass, self._absorbed_partial], laned_kernel=pm.pore_absorb_laned)
            wp.launch(pm.resize_absorbed, dim=C, device=d,
                      inputs=[liq.count, liq.mass, liq.remove_flag, self._abs_scale, self.r0, self.m_nominal],
                      outputs=[liq.radius])
            wp.launch(pm.sum_partials, dim=1, device=d,
                      inputs=[self._absorbed_partial, self._absorbed_partial.shape[0]], outputs=[self._absorbed])
        self._mark("porous_absorb")
        # 2.6 emission (eqs 6-7)
        wp.launch(pm.node_excess, dim=N, device=d, inputs=[self.node_mass, self.node_max_mass],
                  outputs=[self.node_excess])
        wp.copy(self._count0, liq.count)
        wp.launch(pm.emit_liquid, dim=P, device=d,
                  inputs=[self.pore_x, self.pore_v, self.pore_flow, self.pore_nodes, self.pore_wd,
                          self.pore_sat, self.node_excess, self.node_wsum, self.pore_grid.view, self.h_pore,
                          float(math.cos(math.radians(p.cone_angle_deg))), self.liquid_grid.view, self._count0,
                          liq.x, liq.v, liq.mass, liq.radius, liq.ids, liq.density, liq.remove_flag,
                          liq.drip_age, self._touched, liq.count, liq.next_id, C, self.boundary_grid.view,
                          self._bnd_count, self._bnd_x, self.m_min, self.m_max, self.r0, self.m_nominal,
                          self.rho0],
                  outputs=[self.pore_pending, self.node_mass, self._stats])
        wp.launch(pm.resize_touched, dim=C, device=d,
                  inputs=[liq.count, liq.mass, liq.radius, self._touched, self.r0, self.m_nominal])
        self._mark("porous_emit")
        # 2.7 diffusion (eqs 8-9) in n sub-steps of dt_d / n, dt_d = diffusion_interval x dt: every
        # diffusion_interval-th substep (diffusion_active, on the device), for the time since the last
        if p.k_d > 0.0:
            k = self.diffusion_interval
            self.stats["diffusion_substeps"] = self.diffusion_substeps(float(dt) * k)
            if k > 1:
                wp.launch(pm.diffusion_tick, dim=1, device=d, inputs=[self.diffusion_clock, k, self.diffusion_active])
            if self.concurrent_diffusion:
                # deferred to the start of the next substep (fork_diffusion) or the frame's end
                # (flush_diffusion): armed here, at these pore positions
                wp.copy(self.diffusion_x, self.pore_x)
                self._diffusion_dt = float(dt)
                if k == 1:
                    self.diffusion_active.fill_(1)
                self._mark("porous_diffusion")
                return  # (the wet weight for the cloth follows the diffusion)
            if self.pair_lists:  # Verlet lists: rebuilt on the device once a pore moved half the skin
                wp.launch(pm.pore_pairs_check, dim=P, device=d,
                          inputs=[self.pore_x, self.pair_x_ref, self.pair_half_skin ** 2], outputs=[self.pair_need])
                run_if(self.pair_need, self._build_pairs)
            self._diffusion(self.pore_x, k > 1, dt)
            self._mark("porous_diffusion")
        # new drips (drip_age = 0) are aged, speed-capped and density-limited for
        # drip_limit_frames by the liquid (Solenthaler & Gross 2011)
        # wet weight and saturation for the cloth (item 7)
        self._write_cloth()

    def _place_pores(self, grid: bool):
        """Pore particles at the cloth's current positions (pore_x, pore_v), and with `grid`
        sorted into pore_grid (the porous stages' walks)."""
        wp.launch(interpolate_pores, dim=self.pore_count, device=self.device,
                  inputs=[self.cloth.x, self.cloth.v, self.pore_nodes, self.pore_bary],
                  outputs=[self.pore_x, self.pore_v])
        if grid:
            self.pore_grid.build(self.pore_x, self._pore_count_arr)

    def _diffusion(self, x: wp.array, branch: bool, dt: float):
        """2.7 (eqs 8-9) for the time since the last diffusion step (diffusion_interval x dt) in
        n sub-steps, at pore positions x: each one's saturations after absorption and emission
        (every substep, so what they leave for the output does not depend on whether the
        exchange ran), then the exchange, whose kernels return at once unless
        diffusion_active[0] is 1; with `branch` also behind a conditional node on it."""
        d, N, P = self.device, self.node_count, self.pore_count
        dt_d = float(dt) * self.diffusion_interval
        n = self.diffusion_substeps(dt_d)
        dts = dt_d / n
        for _ in range(n):
            wp.launch(pm.node_saturation, dim=N, device=d, inputs=[self.node_mass, self.node_max_mass],
                      outputs=[self.node_sat, self.node_snap])
            wp.launch(pm.pore_saturation, dim=P, device=d,
                      inputs=[self.pore_nodes, self.pore_wd, self.node_sat, self.node_snap, self.node_wsum],
                      outputs=[self.pore_sat, self.pore_mass])
            if branch:
                run_if(self.diffusion_active, self._diffusion_exchange, dts=dts, x=x)
            else:
                self._diffusion_exchange(dts, x)

    def _deferred_diffusion(self):
        """The pending diffusion of the last porous_step (concurrent diffusion; no conditional
        node: it may run on a side stream), then the wet weight to the cloth, then
        diffusion_active[0] = 0. Run again with nothing pending it changes nothing (the
        saturations and the wet weight are recomputed from the same node masses)."""
        self._diffusion(self.diffusion_x, False, self._diffusion_dt)
        self._write_cloth()
        self.diffusion_active.zero_()

    def fork_diffusion(self, beside: bool = True):
        """Concurrent diffusion, at the start of a substep: the pending diffusion on the side
        stream (`beside`; else now, on the current stream); returns the join, to call before
        anything reads the node masses (the attachment). Otherwise nothing, and the join does
        nothing."""
        if not (self.has_cloth and self.concurrent_diffusion):
            return no_join
        join = run_beside(self._diffusion_stream if beside else None, self.device, self._deferred_diffusion)
        if not beside:
            self._mark("porous_diffusion")
        return join

    def flush_diffusion(self):
        """Concurrent diffusion, at the end of a frame: the pending diffusion now, so the frame's
        checks, output and state are those of the serial order."""
        if self.has_cloth and self.concurrent_diffusion:
            with wp.ScopedDevice(self.device):
                self._deferred_diffusion()

    def _diffusion_exchange(self, dts: float, x=None):
        """One diffusion sub-step of dts [s] (eqs 8-9): each pore's demand (the no-negative
        limiter), then the pair exchange into the node masses; kernels that return at once
        when diffusion_active[0] == 0 (an eager substep between two diffusion steps)."""
        p, d, P = self.params, self.device, self.pore_count
        x = self.pore_x if x is None else x
        if self.pair_lists:
            wp.launch(pm.diffusion_demand_listed, dim=P, device=d,
                      inputs=[x, self.pore_sat, self.pore_volume, self.pore_mass,
                              self.pore_grid.view, self.pair_count, self.pairs, P, self.pair_cap, self.h_pore,
                              float(p.k_d), float(p.eta_d), self.gdir, dts, self.diffusion_active],
                      outputs=[self._demand])
            wp.launch(pm.diffusion_exchange_listed, dim=P, device=d,
                      inputs=[x, self.pore_sat, self.pore_volume, self.pore_mass, self._demand,
                              self.pore_grid.view, self.pair_count, self.pairs, P, self.pair_cap,
                              self.pore_nodes, self.pore_wd, self.node_snap, self.node_wsum, self.h_pore,
                              float(p.k_d), float(p.eta_d), self.gdir, dts, self.diffusion_active],
                      outputs=[self.node_mass])
        else:
            self._pore_walk(pm.diffusion_demand, pm.diffusion_demand_coop,
                            inputs=[x, self.pore_sat, self.pore_volume, self.pore_mass,
                                    self.pore_grid.view, self.h_pore, float(p.k_d), float(p.eta_d), self.gdir,
                                    dts, self.diffusion_active],
                            outputs=[self._demand], laned_kernel=pm.diffusion_demand_laned)
            self._pore_walk(pm.diffusion_exchange, pm.diffusion_exchange_coop,
                            inputs=[x, self.pore_sat, self.pore_volume, self.pore_mass, self._demand,
                                    self.pore_grid.view, self.pore_nodes, self.pore_wd, self.node_snap,
                                    self.node_wsum, self.h_pore, float(p.k_d), float(p.eta_d), self.gdir, dts,
                                    self.diffusion_active],
                            outputs=[self.node_mass], laned_kernel=pm.diffusion_exchange_laned)

    # ------------------------------------------------------------------ ledger
    def _ledger_sums(self):
        if self._device_ledger is None:
            self._device_ledger = _ledger.DeviceLedger(self.device)
        return self._device_ledger

    def launch_ledger(self) -> dict:
        """Queue the ledger's device sums; returns the words `ledger(host)` reads, as (array,
        count) by name, for a batched copy (Simulation.end_frame_checks)."""
        dl = self._ledger_sums()
        dl.launch(self.liquid, self.node_mass if self.has_cloth else None,
                  self.pore_pending if self.has_cloth else None)
        return {"coupler.ledger": (dl.sums, dl.sums.shape[0])}

    def ledger(self, host=None) -> dict:
        """Mass ledger [kg]: injected, free, in_flight, absorbed, killed and the relative error
        (the sums on the device, `ledger.DeviceLedger`: one small read; with `host`, after
        `launch_ledger`, its words already copied to the host)."""
        dl = self._ledger_sums()
        if host is None:
            sums = dl.read(self.liquid, self.node_mass if self.has_cloth else None,
                           self.pore_pending if self.has_cloth else None)
        else:
            sums = dl.finish(host["coupler.ledger"])
        emitted, free, in_flight, absorbed, killed = sums
        out = _ledger.compute_ledger(emitted + self.injected_initial, free, in_flight, absorbed, killed)
        self._last_ledger = out
        return out

    def check_ledger(self, host=None):
        """Once per frame: raise RuntimeError('mass ledger drifted ...') beyond 1e-5 relative.
        host: as for `ledger`."""
        self.frame_count += 1
        led = self.ledger(host)
        _ledger.check(led, frame=self.frame_count)
        return led

    def frame_state(self) -> dict:
        """Ledger numbers (`ledger_<key>`, float64) and, with cloth, the pore particles: the
        ledger's sums and the pore arrays come to the host in one batch (one wait)."""
        if self._staging is None:
            self._staging = HostStaging(self.device)
        reads = self.launch_ledger()
        reads.update(self.frame_state_reads())
        return self.frame_state_from(self._staging.fetch(reads))

    def frame_state_reads(self) -> dict:
        """The pore arrays `frame_state` copies, as (array, count) by name (the ledger's words
        are `launch_ledger`'s)."""
        if not self.has_cloth:
            return {}
        P = self.pore_count
        return {"pore_x": (self.pore_x, P), "pore_saturation": (self.pore_sat, P)}

    def frame_state_from(self, host: dict, ledger: dict | None = None) -> dict:
        """`frame_state` from the host copies of `launch_ledger` and `frame_state_reads` (or the
        ledger already computed from them: `ledger`)."""
        if ledger is None:
            ledger = self.ledger(host)
        out = {"ledger_" + k: np.float64(v) for k, v in ledger.items()}
        if self.has_cloth:
            out["pore_x"], out["pore_saturation"] = host["pore_x"], host["pore_saturation"]
        return out

    def state_dict(self) -> dict:
        out = {"injected_initial": np.float64(self.injected_initial), "frame_count": np.int64(self.frame_count)}
        if self.has_cloth:
            out["node_mass"] = self.node_mass.numpy().copy()
            out["pore_pending"] = self.pore_pending.numpy().copy()
            out["absorbed_total"] = self._absorbed.numpy().copy()
            out["emission_stats"] = self._stats.numpy().copy()
            out["diffusion_clock"] = self.diffusion_clock.numpy().copy()
            pf = getattr(self.liquid, "pore_force", None)
            if self.concurrent_cloth and pf is not None and pf.shape[0] == self.pore_count:
                out["pore_force"] = pf.numpy().copy()  # (the next cloth step's liquid force)
            if self.predict_liquid_force:
                out["node_force_predicted"] = self.node_force_predicted.numpy().copy()
            if self.compliant_pores:  # (A6) reads the last attachment's (A2) and its inertia
                out["pore_added_mass"] = self.pore_added_mass.numpy().copy()
                out["yield_inertia"] = self.yield_inertia.numpy().copy()
        return out

    def load_state_dict(self, d: dict):
        if self.has_cloth:
            self._pore_grid_current = False  # the cloth's positions are loaded too
            self.pair_need.fill_(1)  # (and the pore pair lists rebuilt from them)
        if "injected_initial" in d:
            self.injected_initial = float(d["injected_initial"])
        if "frame_count" in d:
            self.frame_count = int(d["frame_count"])
        if not self.has_cloth:
            return
        if "node_mass" in d:
            self.node_mass.assign(np.asarray(d["node_mass"], np.float64))
        if "pore_pending" in d:
            self.pore_pending.assign(np.asarray(d["pore_pending"], np.float64))
        if "absorbed_total" in d:
            self._absorbed.assign(np.asarray(d["absorbed_total"], np.float64))
        if "emission_stats" in d:
            self._stats.assign(np.asarray(d["emission_stats"], np.float64))
        if "diffusion_clock" in d:
            self.diffusion_clock.assign(np.asarray(d["diffusion_clock"], np.int32))
        if self.concurrent_diffusion:
            self.diffusion_active.zero_()  # (a state is saved after the frame's diffusion)
        if "node_force_predicted" in d and self.predict_liquid_force:
            self.node_force_predicted.assign(np.asarray(d["node_force_predicted"], np.float32))
        if "pore_added_mass" in d and self.compliant_pores:
            self.pore_added_mass.assign(np.asarray(d["pore_added_mass"], np.float32))
        pf = getattr(self.liquid, "pore_force", None)
        if "pore_force" in d and pf is not None and pf.shape[0] == self.pore_count:
            pf.assign(np.asarray(d["pore_force"], np.float32))
        with wp.ScopedDevice(self.device):
            self._write_cloth()
            if self.compliant_pores:
                if "yield_inertia" in d:
                    self.yield_inertia.assign(np.asarray(d["yield_inertia"], np.float32).reshape(-1, 2))
                else:  # (a checkpoint written before the inertia was kept: made again)
                    self.update_yield_inertia()
