"""Cloth solver: every cloth of a scene in one node array.

One `step(h)` (docs/architecture.md, substep item 6):

0. wet cohesion (adhesion_lin2014.py, when `scene.adhesion.enabled`): wet friction from
   `node_saturation`, bonds of wet vertices to the cloth layers and colliders they touch;
1. projective dynamics, Jacobi + Chebyshev (pd_wang2015.py) with the node mass
   m = node_solid_mass + node_liquid_mass and the coupler's `external_force`; the wet bonds
   act on the inertial targets before the iterations and on the result after them
   (`contact_adhesion` = bond force per node);
2. collisions (collisions_bridson2002.py): proximity repulsion, continuous vertex-triangle and
   edge-edge tests against the moving colliders and the cloth itself, Coulomb friction,
   `collision.iterations` passes, then the fail-safe;
3. v = (x_{n+1} - x_n) / h, `external_force` cleared.

With zero cloths every method is a cheap no-op.
"""

from __future__ import annotations

import numpy as np
import warp as wp
from ..build_options import module_options

from ..spec import SceneSpec
from .constraints import bending_hinges, lumped_mass, nearest_pin_paths, triangle_rest_data, unique_edges
from .device_loops import check_block_dim
from .pd_wang2015 import JacobiPD, momentum_defect, remove_momentum_defect
from .strain_limit_provot1995 import StrainLimiter
from ..host_copies import HostStaging
from ..grid_barrier import GridBarrier

wp.set_module_options(module_options("cloth"))  # forward-only kernels; fast math per WICK_FAST_MATH

STRAIN_LIMIT_RELAX = 1.5
"""Over-relaxation of the averaged (Jacobi) strain-limiting corrections [-]."""


@wp.kernel
def vertex_normals(
    x: wp.array(dtype=wp.vec3),
    tri_indices: wp.array(dtype=wp.int32),
    node_tri_start: wp.array(dtype=wp.int32),
    node_tri: wp.array(dtype=wp.int32),
    normal: wp.array(dtype=wp.vec3),
):
    """Area-weighted unit normal of node i: the sum of (x1 - x0) x (x2 - x0) over the triangles
    around it (their CSR, in increasing triangle order: the same sum on every run),
    normalised; zero where that sum is zero. For the output of every frame, on the device."""
    i = wp.tid()
    acc = wp.vec3(0.0)
    for q in range(node_tri_start[i], node_tri_start[i + 1]):
        t = node_tri[q] // 3
        a = x[tri_indices[3 * t]]
        acc = acc + wp.cross(x[tri_indices[3 * t + 1]] - a, x[tri_indices[3 * t + 2]] - a)
    ln = wp.length(acc)
    if ln > 0.0:
        acc = acc / ln
    normal[i] = acc


@wp.kernel
def _interpolate_pins(
    times: wp.array(dtype=float),
    targets: wp.array(dtype=wp.vec3),
    slot_start: wp.array(dtype=wp.int32),
    slot_cloth: wp.array(dtype=wp.int32),
    cloth_sample_start: wp.array(dtype=wp.int32),
    cloth_sample_count: wp.array(dtype=wp.int32),
    cloth_pin_count: wp.array(dtype=wp.int32),
    cloth_target_start: wp.array(dtype=wp.int32),
    t: float,
    out: wp.array(dtype=wp.vec3),
):
    """Pin target of slot p at time t: linear in time between samples, clamped at the ends."""
    p = wp.tid()
    c = slot_cloth[p]
    j = p - slot_start[c]  # pin index within its cloth
    s0 = cloth_sample_start[c]
    ns = cloth_sample_count[c]
    npin = cloth_pin_count[c]
    base = cloth_target_start[c]  # targets of cloth c are stored [sample, pin] from here
    if ns == 1 or t <= times[s0]:
        out[p] = targets[base + j]
        return
    if t >= times[s0 + ns - 1]:
        out[p] = targets[base + (ns - 1) * npin + j]
        return
    k = int(0)
    for q in range(ns - 1):
        if times[s0 + q] <= t:
            k = q
    ta = times[s0 + k]
    tb = times[s0 + k + 1]
    a = (t - ta) / wp.max(tb - ta, 1.0e-12)
    out[p] = targets[base + k * npin + j] * (1.0 - a) + targets[base + (k + 1) * npin + j] * a


@wp.kernel
def _finish_step(
    x0: wp.array(dtype=wp.vec3),
    x1: wp.array(dtype=wp.vec3),
    inv_h: float,
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    f_ext: wp.array(dtype=wp.vec3),
    defect: wp.array(dtype=wp.vec3),
    inertia: wp.array(dtype=wp.mat33),
):
    """v = (x_{n+1} - x_n) / h, x = x_{n+1}, f_ext cleared, and the per-cloth momentum sums of
    pd_wang2015.momentum_defect cleared for the next substep (no memsets of their own)."""
    i = wp.tid()
    v[i] = (x1[i] - x0[i]) * inv_h
    x[i] = x1[i]
    f_ext[i] = wp.vec3(0.0)
    if i < defect.shape[0]:
        defect[i] = wp.vec3(0.0)
        inertia[i] = wp.mat33(0.0)


class ClothSolver:
    """Projective-dynamics cloth (Wang 2015 Jacobi + Chebyshev) with Bridson 2002 collisions.

    Args:
        scene: the scene spec (all `scene.cloths` are concatenated).
        device: Warp device.
        colliders: optional `wick.solver.colliders.ColliderSet` shared with the liquid; when
            None the solver builds its own from `scene.colliders` and updates it in
            `update_control`.
    """

    def __init__(self, scene: SceneSpec, device=None, colliders=None):
        self.scene = scene
        self.device = wp.get_device(device)
        self.cloth_ranges = []
        """(name, node_start, node_end, tri_start, tri_end) of every cloth."""
        self.time = 0.0
        self.mark = None
        """Optional `mark(stage_name)` called after PD, strain limiting and collisions
        (benchmark profiling; set by Simulation._device_substep)."""
        xs, tris, masses, vels, sats = [], [], [], [], []
        mats_t, mats_n = [], []
        pins = []
        n0 = t0 = 0
        for ci, c in enumerate(scene.cloths):
            v = np.asarray(c.vertices, np.float32).reshape(-1, 3)
            t = np.asarray(c.triangles, np.int32).reshape(-1, 3)
            self.cloth_ranges.append((c.name, n0, n0 + len(v), t0, t0 + len(t)))
            xs.append(v)
            tris.append(t + n0)
            m = lumped_mass(v, t, c.material.areal_density)
            if (m <= 0).any():  # nodes in no triangle: a tiny mass so they fall freely
                m = np.where(m > 0, m, 1e-6 * max(float(m.max()), 1e-9)).astype(np.float32)
            masses.append(m)
            vels.append(np.tile(np.asarray(c.initial_velocity, np.float32), (len(v), 1)))
            sats.append(np.full(len(v), c.initial_saturation, np.float32))
            mats_t.append(np.full(len(t), ci, np.int32))
            mats_n.append(np.full(len(v), ci, np.int32))
            pins.append(np.asarray(c.pin_indices, np.int32).reshape(-1))
            n0 += len(v)
            t0 += len(t)
        self.node_count = n0
        """Total number of cloth nodes N [count]."""
        self.tri_count = t0
        """Total number of cloth triangles T [count]."""
        N, T = n0, t0
        d = self.device
        cat3 = lambda a: np.concatenate(a).astype(np.float32) if a else np.zeros((0, 3), np.float32)
        cat1 = lambda a, dt: np.concatenate(a).astype(dt) if a else np.zeros(0, dt)
        x_host = cat3(xs)
        tri_host = np.concatenate(tris).astype(np.int32) if tris else np.zeros((0, 3), np.int32)
        self.x = wp.array(x_host, dtype=wp.vec3, device=d)
        """Node positions [m], shape [N], vec3."""
        self.v = wp.array(cat3(vels), dtype=wp.vec3, device=d)
        """Node velocities [m/s], shape [N], vec3."""
        self.tri_indices = wp.array(tri_host.reshape(-1), dtype=wp.int32, device=d)
        """Triangle node indices (global), shape [3T], int32."""
        self.node_solid_mass = wp.array(cat1(masses, np.float32), dtype=wp.float32, device=d)
        """Solid mass per node [kg], shape [N], float32 (areal density x area share)."""
        self.node_liquid_mass = wp.zeros(N, dtype=wp.float32, device=d)
        """Absorbed liquid mass per node [kg], shape [N], float32 (filled by the coupler)."""
        self.node_added_mass = wp.zeros(N, dtype=wp.float32, device=d)
        """Added (virtual) mass per node [kg], shape [N], float32: the free liquid in contact
        that the node must move along with it (written by the coupler before every step; zero
        without liquid). It enters the PD inertia along `node_added_normal` only, never the
        weight (solver/coupling/added_mass.py)."""
        self.node_added_normal = wp.zeros(N, dtype=wp.vec3, device=d)
        """Unit normal of each node for the added mass [-], shape [N], vec3."""
        self.added_mass_tangential = float(getattr(getattr(scene, "coupling", None), "tangential", 1.0))
        """tau in [0, 1]: the part of `node_added_mass` that also acts tangentially (1 = isotropic,
        0 = along node_added_normal only) [-]."""
        self.external_force = wp.zeros(N, dtype=wp.vec3, device=d)
        """External force per node [N], shape [N], vec3 (added by the coupler, cleared by step)."""
        self.node_saturation = wp.array(cat1(sats, np.float32), dtype=wp.float32, device=d)
        """Node saturation s_n [-], shape [N], float32 (written by the coupler)."""
        self.contact_adhesion = wp.zeros(N, dtype=wp.float32, device=d)
        """Magnitude of the wet adhesion force on each node in the last substep [N], shape [N],
        float32 (adhesion_lin2014.py; zero when dry)."""
        self._normals = None
        """Unit vertex normals of the last output [-], shape [N], vec3: made by frame_state's
        first call (never in a substep), as is `_staging` (its pinned host buffers)."""
        self._staging = None
        if N == 0:
            self.pd = None
            self.collisions = None
            return

        # ---- materials, per triangle / node ------------------------------------------------
        mats = [c.material for c in scene.cloths]
        tri_cloth = cat1(mats_t, np.int32)
        node_cloth = cat1(mats_n, np.int32)
        self.node_cloth = node_cloth
        free = np.array([len(np.asarray(c.pin_indices).reshape(-1)) == 0 for c in scene.cloths], np.int32)
        self._free_cloths = bool(free.any())
        """Some cloth has no pins: its PD result is shifted to conserve momentum exactly
        (pd_wang2015.momentum_defect; a fixed number of Jacobi iterations does not)."""
        self._node_cloth = wp.array(node_cloth.astype(np.int32), dtype=wp.int32, device=d)
        self._cloth_free = wp.array(free, dtype=wp.int32, device=d)
        self._defect = wp.zeros(len(free), dtype=wp.vec3, device=d)
        self._inertia = wp.zeros(len(free), dtype=wp.mat33, device=d)
        dm_inv, area = triangle_rest_data(x_host, tri_host)
        self.tri_rest_area = area
        """Rest area per triangle [m^2] (host), float32[T]."""
        ks = np.array([m.stretch_stiffness for m in mats], np.float32)[tri_cloth] * area
        ksh = np.array([m.shear_stiffness for m in mats], np.float32)[tri_cloth] * area
        self.tri_dm_inv = wp.array(dm_inv, dtype=wp.mat22, device=d)
        """Inverse rest shape D_m^{-1} [1/m], shape [T], mat22."""
        self.tri_w_strain = wp.array(ks, dtype=float, device=d)
        """Strain-constraint weight stretch_stiffness x rest area [N m], shape [T], float32."""
        self.tri_w_shear = wp.array(ksh, dtype=float, device=d)
        """Shear-constraint weight shear_stiffness x rest area [N m], shape [T], float32."""
        self.tri_compress = wp.array(np.array([m.compress_limit for m in mats], np.float32)[tri_cloth], dtype=float, device=d)
        """Lower singular-value limit [-], shape [T], float32."""
        self.tri_stretch = wp.array(np.ones(len(tri_cloth), np.float32), dtype=float, device=d)
        """Upper end of the stress-free range of the singular values [-], shape [T], float32: 1,
        so the fabric is elastic (tension = stretch_stiffness x (sigma - 1)) as soon as it is
        longer than at rest; `stretch_limit` is the hard limit of the strain-limiting passes.
        (Clamping at stretch_limit instead would make the cloth free up to the limit: a
        corner-pinned sheet would then hang at the limit whatever it weighs.)"""
        hinge, K, rest, asum = bending_hinges(x_host, tri_host)
        hinge_cloth = node_cloth[hinge[:, 0]] if len(hinge) else np.zeros(0, np.int32)
        kb = np.array([m.bend_stiffness for m in mats], np.float32)[hinge_cloth] * 3.0 / np.maximum(asum, 1e-20)
        kb = np.where(asum > 1e-14, kb, 0.0).astype(np.float32)
        self.hinge = wp.array(hinge, dtype=wp.vec4i, device=d)
        """Bending hinges (edge nodes 0, 1; opposite nodes 2, 3), shape [H], vec4i."""
        self.hinge_K = wp.array(K, dtype=wp.vec4, device=d)
        """Bergou 2006 isometric-bending stencil [-], shape [H], vec4."""
        self.hinge_rest = wp.array(np.linalg.norm(rest, axis=1).astype(np.float32) if len(rest) else np.zeros(0, np.float32), dtype=float, device=d)
        """Rest length |sum_k K_k x_k| [m], shape [H], float32 (0 for flat rest cloth)."""
        self.hinge_w = wp.array(kb, dtype=float, device=d)
        """Bending weight bend_stiffness x 3 / (A_0 + A_1) [N/m], shape [H], float32."""
        # static part of the Jacobi diagonal: sum w |g_k|^2 + sum w_b K_k^2
        g1 = dm_inv[:, 0, :].astype(np.float64)
        g2 = dm_inv[:, 1, :].astype(np.float64)
        g0 = -(g1 + g2)
        wt = (ks + ksh).astype(np.float64)
        diag = np.zeros(N)
        for k, g in enumerate((g0, g1, g2)):
            np.add.at(diag, tri_host[:, k], wt * np.einsum("ij,ij->i", g, g))
        for k in range(4):
            if len(hinge):
                np.add.at(diag, hinge[:, k], kb.astype(np.float64) * K[:, k].astype(np.float64) ** 2)
        self.node_diag = wp.array(diag.astype(np.float32), dtype=float, device=d)
        """Static diagonal of the PD global matrix [N/m], shape [N], float32."""
        self.node_damping = wp.array(np.array([m.damping for m in mats], np.float32)[node_cloth], dtype=float, device=d)
        """Velocity damping rate [1/s], shape [N], float32."""
        self.node_thickness = np.array([m.thickness for m in mats], np.float32)[node_cloth]
        self.node_friction = np.array([m.friction for m in mats], np.float32)[node_cloth]

        # ---- pins -------------------------------------------------------------------------
        slot = np.full(N, -1, np.int32)
        slot_start, slot_cloth, times, targets = [], [], [], []
        s_start, s_count, p_count, tg_start = [], [], [], []
        p0 = 0
        for ci, (c, pidx) in enumerate(zip(scene.cloths, pins)):
            name, a, b, _, _ = self.cloth_ranges[ci]
            slot_start.append(p0)
            p_count.append(len(pidx))
            s_start.append(sum(s_count))
            if len(pidx) and (pidx.min() < 0 or pidx.max() >= b - a):
                raise ValueError(f"cloth {name}: pin index out of range [0, {b - a})")
            slot[a + pidx] = p0 + np.arange(len(pidx), dtype=np.int32)
            slot_cloth.append(np.full(len(pidx), ci, np.int32))
            if c.pin_sample_times is not None and c.pin_targets is not None and len(pidx):
                st = np.asarray(c.pin_sample_times, np.float64).reshape(-1)
                tg = np.asarray(c.pin_targets, np.float32).reshape(len(st), len(pidx), 3)
            else:
                st = np.zeros(1)
                tg = x_host[a + pidx][None]
            tg_start.append(sum(len(q) for q in targets))
            s_count.append(len(st))
            times.append(st.astype(np.float32))
            targets.append(tg.reshape(-1, 3))
            p0 += len(pidx)
        self.pin_count = p0
        self.node_pin_slot = wp.array(slot, dtype=wp.int32, device=d)
        """Pin slot of each node (-1 = free), shape [N], int32."""
        self.pin_target = wp.array(x_host[slot >= 0][np.argsort(slot[slot >= 0])] if p0 else np.zeros((0, 3), np.float32),
                                   dtype=wp.vec3, device=d)
        """Current pin targets [m], shape [P], vec3 (set by update_control)."""
        self._pin_times = wp.array(np.concatenate(times), dtype=float, device=d)
        self._pin_samples = wp.array(np.concatenate(targets).astype(np.float32), dtype=wp.vec3, device=d)
        self._pin_slot_start = wp.array(np.array(slot_start, np.int32), dtype=wp.int32, device=d)
        self._pin_slot_cloth = wp.array(cat1(slot_cloth, np.int32), dtype=wp.int32, device=d)
        self._pin_sample_start = wp.array(np.array(s_start, np.int32), dtype=wp.int32, device=d)
        self._pin_sample_count = wp.array(np.array(s_count, np.int32), dtype=wp.int32, device=d)
        self._pin_count = wp.array(np.array(p_count, np.int32), dtype=wp.int32, device=d)
        self._pin_target_start = wp.array(np.array(tg_start, np.int32), dtype=wp.int32, device=d)
        self.node_inv_mass_scale = wp.array((slot < 0).astype(np.float32), dtype=float, device=d)
        """1 for free nodes, 0 for pinned ones (collisions do not move pins) [-], shape [N]."""

        # ---- solvers ----------------------------------------------------------------------
        p = scene.cloth
        self.node_block_dim = check_block_dim(getattr(p, "node_block_dim", 256), "cloth_solver.node_block_dim")
        """Threads per block of the launches over nodes and constraints (ClothParams.node_block_dim)."""
        self.persistent_loops = bool(getattr(p, "persistent_loops", False))
        """PD and strain limiting each in one persistent launch (ClothParams.persistent_loops)."""
        self.grid_barrier = GridBarrier(d) if self.persistent_loops else None
        """The barrier counter and the sticky failure word of the persistent launches
        (solver/grid_barrier.py; the failure word is read by the frame's health check), or None."""
        self.pd = JacobiPD(N, T, len(hinge), p.pd_iterations, p.chebyshev_rho, p.jacobi_omega, d,
                           tri=tri_host, hinge=hinge, split=p.pd_split,
                           persistent=self.persistent_loops, barrier=self.grid_barrier,
                           lanes=getattr(p, "gather_lanes", 1))
        self.edges = unique_edges(tri_host)
        """Unique cloth edges (host), int32[E, 2]."""
        ecl = node_cloth[self.edges[:, 0]]
        self.edge_indices = wp.array(self.edges, dtype=wp.vec2i, device=d)
        """Unique cloth edges, shape [E], vec2i."""
        self.edge_rest = wp.array(np.linalg.norm(x_host[self.edges[:, 1]] - x_host[self.edges[:, 0]], axis=1).astype(np.float32),
                                  dtype=float, device=d)
        """Rest edge length [m], shape [E], float32."""
        self.edge_compress = wp.array(np.array([m.compress_limit for m in mats], np.float32)[ecl], dtype=float, device=d)
        self.edge_stretch = wp.array(np.array([m.stretch_limit for m in mats], np.float32)[ecl], dtype=float, device=d)
        # long-range attachments to the nearest pin (global pin slots)
        pin_nodes = np.nonzero(slot >= 0)[0]
        pin_nodes = pin_nodes[np.argsort(slot[pin_nodes])]
        src, plen = nearest_pin_paths(N, self.edges, np.linalg.norm(x_host[self.edges[:, 1]] - x_host[self.edges[:, 0]], axis=1), pin_nodes)
        self.tether_count = int((src >= 0).sum())
        self.node_tether_slot = wp.array(src, dtype=wp.int32, device=d)
        """Pin slot each node is tethered to (-1 = none), shape [N], int32."""
        self.node_tether_length = wp.array(plen * np.array([m.stretch_limit for m in mats], np.float32)[node_cloth], dtype=float, device=d)
        """Maximum distance to the tether's pin, stretch_limit x rest path length [m], shape [N], float32."""
        self.strain_limiter = StrainLimiter(self, p.strain_limit_iterations, STRAIN_LIMIT_RELAX, d,
                                            persistent=self.persistent_loops, barrier=self.grid_barrier,
                                            lanes=getattr(p, "gather_lanes", 1))
        """Tethers + strain-limiting passes, one launch per pass or all in one persistent launch
        (strain_limit_provot1995.py)."""
        self.collisions = None
        if scene.colliders or scene.collision.self_collision or scene.collision.ccd:
            from .collisions_bridson2002 import BridsonCollisions

            self.collisions = BridsonCollisions(self, scene, colliders, d)
        self.adhesion = None
        """Wet cohesion (adhesion_lin2014.WetAdhesion), None when off or without collisions."""
        if scene.adhesion.enabled and self.collisions is not None:
            from .adhesion_lin2014 import WetAdhesion

            self.adhesion = WetAdhesion(self, scene, d)
        self.update_control(0.0)

    # ----------------------------------------------------------------------------------
    def update_control(self, t: float):
        """Pin targets (and owned colliders) at time t [s]."""
        if self.node_count == 0:
            return
        self.time = float(t)
        if self.pin_count:
            wp.launch(_interpolate_pins, dim=self.pin_count, device=self.device,
                      inputs=[self._pin_times, self._pin_samples, self._pin_slot_start, self._pin_slot_cloth,
                              self._pin_sample_start, self._pin_sample_count, self._pin_count,
                              self._pin_target_start, float(t)],
                      outputs=[self.pin_target])
        if self.collisions is not None:
            self.collisions.update_control(t)

    def prepare_step(self):
        """The part of `step` that reads only the cloth as it stands at the start of the substep
        (positions, saturation, colliders): the wet bonds' search (adhesion_lin2014.prepare).
        Run ahead of `step(dt, prepared=True)` (beside the liquid step: coupling.overlap_cloth_prep)."""
        if self.node_count and self.adhesion is not None:
            self.adhesion.prepare()

    def step(self, dt: float, prepared: bool = False):
        """Advance the cloth by one substep dt [s]; `prepared`: `prepare_step` has run for it.

        Reads nothing back from the device, synchronises nothing and allocates nothing (the
        data-dependent loops run on the device, device_loops.py), so the substep can be
        recorded in a CUDA graph with `wp.ScopedCapture` after one eager call; dt is baked into
        the graph (docs/cloth.md, "GPU execution")."""
        if self.node_count == 0:
            return
        mark = self.mark or (lambda name: None)
        if self.adhesion is not None:
            if not prepared:
                self.prepare_step()  # wet friction, adhesion pairs at x_n (adhesion_lin2014.py)
            self.pd.solve(self, dt, self.adhesion.apply)  # bonds move the inertial targets
            self.adhesion.correct(self.pd.xk, dt)  # and hold against the elastic forces
        else:
            self.pd.solve(self, dt)
        mark("cloth_pd")
        self.strain_limiter.apply(self.pd.xk)  # tethers, then the strain-limiting passes
        mark("cloth_strain_limit")
        if self._free_cloths:  # cloths without pins keep the momentum of their forces exactly
            # (_defect / _inertia are zero here: construction, then _finish_step clears them)
            wp.launch(momentum_defect, dim=self.node_count, device=self.device,
                      inputs=[self.pd.xk, self.pd.s, self.node_solid_mass, self.node_liquid_mass, self.node_added_mass,
                              self.node_added_normal, self._node_cloth, self._cloth_free,
                              float(self.added_mass_tangential)],
                      outputs=[self._defect, self._inertia])
            wp.launch(remove_momentum_defect, dim=self.node_count, device=self.device,
                      inputs=[self.pd.xk, self._node_cloth, self._cloth_free, self._defect, self._inertia])
        if self.collisions is not None:
            self.collisions.resolve(self.pd.x0, self.pd.xk, dt, mark)  # (marks its iterations and fail-safe)
        mark("cloth_collisions")
        wp.launch(_finish_step, dim=self.node_count, device=self.device,
                  inputs=[self.pd.x0, self.pd.xk, 1.0 / dt],
                  outputs=[self.x, self.v, self.external_force, self._defect, self._inertia])

    # ----------------------------------------------------------------------------------
    def stats(self, reset: bool = True) -> dict:
        """Passes of the cloth substep's loops, for benchmarks (reads the device: call it once
        per frame, never inside a substep). Fixed per substep: `pd_iterations`; data-dependent:
        `strain_limit_passes` of the last substep (StrainLimiter.PREFIX, or all
        `strain_limit_iterations` when the cloth was still off its limits after those); (device counters, collisions_bridson2002.py
        `pass_stats`): `collision_iterations` and `failsafe_passes` of the last substep,
        `collision_iterations_mean` / `_max`, `failsafe_passes_mean` / `_max` and
        `collision_iterations_at_cap` over the `collision_substeps` since the previous call
        (reset=True starts a new window); `adhesion_passes` = projected Jacobi passes of the
        wet bonds in the last substep (0 when no bond: the branch is skipped on the device);
        plus the cumulative collision counters (`ccd_hits`, `failsafe_reverts`,
        `failsafe_full_reverts`, `collider_inside_projections`, `collider_edge_hits`)."""
        if self.node_count == 0:
            return {}
        out = {"pd_iterations": int(self.pd.iterations),
               "strain_limit_passes": int(self.strain_limiter.passes_last_substep())}
        if self.collisions is not None:
            out.update(self.collisions.pass_stats(reset))
            out.update(self.collisions.stats())
        if self.adhesion is not None:
            from .adhesion_lin2014 import ITERATIONS

            out["adhesion_passes"] = 2 * ITERATIONS * int(self.adhesion.bonds_last.numpy()[0])
        return out

    def topology(self) -> dict:
        """name -> (faceVertexCounts int32[T], faceVertexIndices int32[3T]) of every cloth."""
        tri = self.tri_indices.numpy().reshape(-1, 3)
        out = {}
        for name, n0, n1, t0, t1 in self.cloth_ranges:
            t = tri[t0:t1] - n0
            out[name] = (np.full(len(t), 3, np.int32), t.reshape(-1).astype(np.int32))
        return out

    def frame_state(self) -> dict:
        """Host numpy arrays of every cloth: points [m], velocities [m/s], unit normals
        (area-weighted, computed on the device: `vertex_normals`), wetness, adhesion [N]. One
        wait on the device for all of them (host_copies.HostStaging)."""
        if self.node_count == 0:
            return {}
        if self._staging is None:
            self._staging = HostStaging(self.device)
        return self.frame_state_from(self._staging.fetch(self.frame_state_reads()))

    def frame_state_reads(self) -> dict:
        """What `frame_state` copies, as (array, count) by name, after queueing the normals'
        kernel (so a copy queued now holds this frame's normals)."""
        if self.node_count == 0:
            return {}
        N = self.node_count
        if self._normals is None:
            self._normals = wp.zeros(N, dtype=wp.vec3, device=self.device)
        wp.launch(vertex_normals, dim=N, inputs=[self.x, self.tri_indices, self.pd.node_tri_start, self.pd.node_tri],
                  outputs=[self._normals], device=self.device)
        return {"x": (self.x, N), "v": (self.v, N), "n": (self._normals, N),
                "s": (self.node_saturation, N), "a": (self.contact_adhesion, N)}

    def frame_state_from(self, h: dict) -> dict:
        """`frame_state` from the host copies of `frame_state_reads`."""
        if self.node_count == 0:
            return {}
        out = {}  # (slices of the fetched arrays, which are this output's own)
        for name, n0, n1, t0, t1 in self.cloth_ranges:
            out[f"cloth_{name}_points"] = h["x"][n0:n1]
            out[f"cloth_{name}_velocities"] = h["v"][n0:n1]
            out[f"cloth_{name}_normals"] = h["n"][n0:n1]
            out[f"cloth_{name}_wetness"] = h["s"][n0:n1]
            out[f"cloth_{name}_contact_adhesion"] = h["a"][n0:n1]
        return out

    _STATE = ("x", "v", "node_liquid_mass", "node_saturation", "contact_adhesion", "external_force")
    # (external_force between substeps: the momentum of the liquid-cloth CCD waiting for the
    # next cloth step, coupling/liquid_cloth_ccd.py)

    def state_dict(self) -> dict:
        """Everything needed for an identical continuation (host numpy)."""
        if self.node_count == 0:
            return {}
        out = {k: getattr(self, k).numpy().copy() for k in self._STATE}  # copies: CPU arrays alias
        out["time"] = np.float64(self.time)
        if self.collisions is not None:
            out.update({"collisions." + k: v for k, v in self.collisions.state_dict().items()})
        if self.adhesion is not None:
            out.update({"adhesion." + k: v for k, v in self.adhesion.state_dict().items()})
        return out

    def load_state_dict(self, d: dict):
        if self.node_count == 0:
            return
        for k in self._STATE:
            if k in d:
                getattr(self, k).assign(np.asarray(d[k]))
        if "time" in d:
            self.update_control(float(d["time"]))
        if self.collisions is not None:
            self.collisions.load_state_dict({k[11:]: v for k, v in d.items() if k.startswith("collisions.")})
        if self.adhesion is not None:
            self.adhesion.load_state_dict({k[9:]: v for k, v in d.items() if k.startswith("adhesion.")})
