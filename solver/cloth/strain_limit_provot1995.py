"""Strain limiting after the dynamics solve (Provot 1995, as in Bridson et al. 2002 sec. 8),
one launch per pass.

Every pass is one Jacobi sweep over the cloth edges: an edge longer than stretch_limit x L0
(shorter than compress_limit x L0) is pulled back to the limit, the correction shared by
inverse mass (pinned nodes do not move), and each node moves by the over-relaxed average of
the corrections it received:

    c_e = d (l - clamp(l, lo L0, hi L0)) / (l (w_a + w_b)),   d = x_b - x_a, l = |d|
    x_i <- x_i + relax (sum_{e with a = i} w_a c_e - sum_{e with b = i} w_b c_e) / n_i

(n_i = edges of i that corrected), written as a gather instead of a scatter with atomics:
node i visits its incident edges in increasing edge order (a fixed order, so the sums are
repeatable on the GPU too) and writes into the other of two position buffers. The first pass
also applies the long-range attachments (Kim, Chentanez & Mueller 2012) to every position it
reads, so the tether pass needs no launch of its own. `StrainLimiter.apply(x)` leaves the result in x.

Passes after the first `StrainLimiter.PREFIX` run only when the last of those still found an
edge off its limits by more than `StrainLimiter.TOL` of its rest length (decided on the
device): a cloth within its limits pays two passes, a loaded one all of them.
"""

from __future__ import annotations

import numpy as np
import warp as wp
from ..build_options import module_options

from .device_loops import BLOCK_DIMS
from ..grid_barrier import BLOCK as PERSISTENT_BLOCK, GridBarrier, grid_sync
from ..lanes import device_lanes, lane_sum_float, lane_sum_vec3, laned_dim, use_laned

wp.set_module_options(module_options("cloth"))  # forward-only kernels; fast math per WICK_FAST_MATH

LAUNCH_BLOCK_DIMS = BLOCK_DIMS
"""Block sizes besides 256 of this module's node and constraint launches (device_loops.BLOCK_DIMS)."""


@wp.func
def tethered(x: wp.array(dtype=wp.vec3), j: int, use_tethers: int, tether_slot: wp.array(dtype=wp.int32),
             tether_len: wp.array(dtype=float), pin_target: wp.array(dtype=wp.vec3)):
    """x_j after the tether projection (unilateral: at most tether_len_j from its pin)."""
    xj = x[j]
    if use_tethers == 0:
        return xj
    p = tether_slot[j]
    if p < 0:
        return xj
    d = xj - pin_target[p]
    l = wp.length(d)
    lmax = tether_len[j]
    if l > lmax:
        return pin_target[p] + d * (lmax / l)
    return xj


@wp.func
def limit_strain_part(
    i: int,
    lane: int,
    lanes: int,
    x_in: wp.array(dtype=wp.vec3),
    edges: wp.array(dtype=wp.vec2i),
    rest: wp.array(dtype=float),
    lo: wp.array(dtype=float),
    hi: wp.array(dtype=float),
    inv_mass: wp.array(dtype=float),
    node_edge_start: wp.array(dtype=wp.int32),
    node_edge: wp.array(dtype=wp.int32),
    use_tethers: int,
    tether_slot: wp.array(dtype=wp.int32),
    tether_len: wp.array(dtype=float),
    pin_target: wp.array(dtype=wp.vec3),
    tol: float,
):
    """Lane `lane` of `lanes`'s share of node i's pass (module docstring): the corrections
    (sum, count) of the node's edges lane, lane + lanes, ... (increasing edge order when
    lanes = 1), and 1 when one of them is off its limits by more than tol x its rest length."""
    acc = wp.vec3(0.0)
    n = float(0.0)
    off = int(0)
    k = node_edge_start[i] + lane
    while k < node_edge_start[i + 1]:
        e = node_edge[k]
        k += lanes
        a = edges[e][0]
        b = edges[e][1]
        d = tethered(x_in, b, use_tethers, tether_slot, tether_len, pin_target) - tethered(
            x_in, a, use_tethers, tether_slot, tether_len, pin_target)
        l = wp.length(d)
        l0 = rest[e]
        target = wp.clamp(l, lo[e] * l0, hi[e] * l0)
        if l < 1.0e-12 or wp.abs(target - l) <= 1.0e-7 * l0:
            continue
        if wp.abs(target - l) > tol * l0:
            off = 1
        wa = inv_mass[a]
        wb = inv_mass[b]
        ws = wa + wb
        if ws <= 0.0:
            continue
        c = d * ((l - target) / (l * ws))
        if a == i:
            acc = acc + c * wa
        else:
            acc = acc - c * wb
        n += 1.0
    return acc, n, off


@wp.func
def limit_strain_finish(i: int, acc: wp.vec3, n: float, x_in: wp.array(dtype=wp.vec3), relax: float,
                        use_tethers: int, tether_slot: wp.array(dtype=wp.int32), tether_len: wp.array(dtype=float),
                        pin_target: wp.array(dtype=wp.vec3), x_out: wp.array(dtype=wp.vec3)):
    """x_out[i]: node i (tethered) moved by the over-relaxed average of its n corrections."""
    xi = tethered(x_in, i, use_tethers, tether_slot, tether_len, pin_target)
    if n > 0.0:
        xi = xi + acc * (relax / n)
    x_out[i] = xi


@wp.func
def limit_strain_node(
    i: int,
    x_in: wp.array(dtype=wp.vec3),
    edges: wp.array(dtype=wp.vec2i),
    rest: wp.array(dtype=float),
    lo: wp.array(dtype=float),
    hi: wp.array(dtype=float),
    inv_mass: wp.array(dtype=float),
    node_edge_start: wp.array(dtype=wp.int32),
    node_edge: wp.array(dtype=wp.int32),
    relax: float,
    use_tethers: int,
    tether_slot: wp.array(dtype=wp.int32),
    tether_len: wp.array(dtype=float),
    pin_target: wp.array(dtype=wp.vec3),
    tol: float,
    flag_mode: int,
    flag: wp.array(dtype=wp.int32),
    x_out: wp.array(dtype=wp.vec3),
):
    """One averaged strain-limiting pass for node i, one thread: x_out[i] from x_in.
    flag_mode 1: flag[0] = 0 (node 0; the first of the passes before the check);
    flag_mode 2: flag[0] = 1 when one of the node's edges is off its limits by more than
    tol x its rest length (the last pass before the check, see StrainLimiter.apply); 0: no flag."""
    if flag_mode == 1 and i == 0:
        flag[0] = 0
    acc, n, off = limit_strain_part(i, 0, 1, x_in, edges, rest, lo, hi, inv_mass, node_edge_start, node_edge,
                                    use_tethers, tether_slot, tether_len, pin_target, tol)
    limit_strain_finish(i, acc, n, x_in, relax, use_tethers, tether_slot, tether_len, pin_target, x_out)
    if flag_mode == 2 and off != 0:
        flag[0] = 1


@wp.kernel
def limit_strain_gather(
    x_in: wp.array(dtype=wp.vec3),
    edges: wp.array(dtype=wp.vec2i),
    rest: wp.array(dtype=float),
    lo: wp.array(dtype=float),
    hi: wp.array(dtype=float),
    inv_mass: wp.array(dtype=float),
    node_edge_start: wp.array(dtype=wp.int32),
    node_edge: wp.array(dtype=wp.int32),
    relax: float,
    use_tethers: int,
    tether_slot: wp.array(dtype=wp.int32),
    tether_len: wp.array(dtype=float),
    pin_target: wp.array(dtype=wp.vec3),
    tol: float,
    flag_mode: int,
    flag: wp.array(dtype=wp.int32),
    active: wp.array(dtype=wp.int32),
    x_out: wp.array(dtype=wp.vec3),
):
    """One averaged strain-limiting pass, one thread per node (limit_strain_node). Nothing at
    all when active[0] == 0 (a skipped pass, device_loops.run_if)."""
    i = wp.tid()
    if active[0] == 0:
        return
    limit_strain_node(i, x_in, edges, rest, lo, hi, inv_mass, node_edge_start, node_edge, relax, use_tethers,
                      tether_slot, tether_len, pin_target, tol, flag_mode, flag, x_out)


@wp.func
def _strain_group(
    first: int,
    count: int,
    flag_last: int,
    passed: int,
    tid: int,
    threads: int,
    blocks: int,
    node_count: int,
    x: wp.array(dtype=wp.vec3),
    x_tmp: wp.array(dtype=wp.vec3),
    edges: wp.array(dtype=wp.vec2i),
    rest: wp.array(dtype=float),
    lo: wp.array(dtype=float),
    hi: wp.array(dtype=float),
    inv_mass: wp.array(dtype=float),
    node_edge_start: wp.array(dtype=wp.int32),
    node_edge: wp.array(dtype=wp.int32),
    relax: float,
    tethers: int,
    tether_slot: wp.array(dtype=wp.int32),
    tether_len: wp.array(dtype=float),
    pin_target: wp.array(dtype=wp.vec3),
    tol: float,
    flag: wp.array(dtype=wp.int32),
    counter: wp.array(dtype=wp.int32),
    fail: wp.array(dtype=wp.int32),
):
    """`count` passes from x back into x (through x_tmp; a copy when count is odd), as
    StrainLimiter._passes launches them, with a grid barrier after each; returns the barriers
    passed so far."""
    for k in range(count):
        mode = int(0)
        if flag_last != 0 and k == count - 1:
            mode = 2
        elif flag_last != 0 and k == 0:
            mode = 1
        use_t = int(0)
        if first + k == 0:
            use_t = tethers
        i = tid
        while i < node_count:
            if k % 2 == 0:
                limit_strain_node(i, x, edges, rest, lo, hi, inv_mass, node_edge_start, node_edge, relax, use_t,
                                  tether_slot, tether_len, pin_target, tol, mode, flag, x_tmp)
            else:
                limit_strain_node(i, x_tmp, edges, rest, lo, hi, inv_mass, node_edge_start, node_edge, relax, use_t,
                                  tether_slot, tether_len, pin_target, tol, mode, flag, x)
            i += threads
        passed += 1
        grid_sync(counter, fail, passed * blocks)
    if count % 2 == 1:
        i = tid
        while i < node_count:
            x[i] = x_tmp[i]
            i += threads
        passed += 1
        grid_sync(counter, fail, passed * blocks)
    return passed


@wp.kernel
def limit_strain_persistent(
    x: wp.array(dtype=wp.vec3),
    x_tmp: wp.array(dtype=wp.vec3),
    prefix: int,
    rest_passes: int,
    threads: int,
    blocks: int,
    node_count: int,
    edges: wp.array(dtype=wp.vec2i),
    rest: wp.array(dtype=float),
    lo: wp.array(dtype=float),
    hi: wp.array(dtype=float),
    inv_mass: wp.array(dtype=float),
    node_edge_start: wp.array(dtype=wp.int32),
    node_edge: wp.array(dtype=wp.int32),
    relax: float,
    tethers: int,
    tether_slot: wp.array(dtype=wp.int32),
    tether_len: wp.array(dtype=float),
    pin_target: wp.array(dtype=wp.vec3),
    tol: float,
    more: wp.array(dtype=wp.int32),
    counter: wp.array(dtype=wp.int32),
    fail: wp.array(dtype=wp.int32),
):
    """Every pass of StrainLimiter.apply in one persistent launch (solver/grid_barrier.py): the first `prefix` passes, then, when the last of them flagged an
    edge off its limits (`more`, read by every thread after the barrier), the other
    `rest_passes`; the same passes, buffers and flags as the per-pass launches."""
    tid = wp.tid()
    flag_last = int(0)
    if rest_passes > 0:
        flag_last = 1
    passed = _strain_group(0, prefix, flag_last, 0, tid, threads, blocks, node_count, x, x_tmp, edges, rest, lo, hi,
                           inv_mass, node_edge_start, node_edge, relax, tethers, tether_slot, tether_len, pin_target,
                           tol, more, counter, fail)
    if rest_passes > 0:
        if more[0] != 0:
            _strain_group(prefix, rest_passes, 0, passed, tid, threads, blocks, node_count, x, x_tmp, edges, rest, lo,
                          hi, inv_mass, node_edge_start, node_edge, relax, tethers, tether_slot, tether_len,
                          pin_target, tol, more, counter, fail)


@wp.kernel
def limit_strain_laned(
    x_in: wp.array(dtype=wp.vec3),
    edges: wp.array(dtype=wp.vec2i),
    rest: wp.array(dtype=float),
    lo: wp.array(dtype=float),
    hi: wp.array(dtype=float),
    inv_mass: wp.array(dtype=float),
    node_edge_start: wp.array(dtype=wp.int32),
    node_edge: wp.array(dtype=wp.int32),
    relax: float,
    use_tethers: int,
    tether_slot: wp.array(dtype=wp.int32),
    tether_len: wp.array(dtype=float),
    pin_target: wp.array(dtype=wp.vec3),
    tol: float,
    flag_mode: int,
    flag: wp.array(dtype=wp.int32),
    active: wp.array(dtype=wp.int32),
    node_count: int,
    lanes: int,
    x_out: wp.array(dtype=wp.vec3),
):
    """limit_strain_gather with `lanes` threads per node (solver/lanes.py;
    cloth_solver.gather_lanes): lane l visits the node's edges l, l + lanes, ... (in increasing
    edge order when lanes = 1: limit_strain_node bit for bit), the lanes' corrections and
    counts are summed by warp shuffles, and the node's first lane moves it."""
    tid = wp.tid()
    if active[0] == 0:  # (the same for every thread: the whole launch is skipped)
        return
    i = tid // lanes
    lane = tid - i * lanes
    acc = wp.vec3(0.0)
    n = float(0.0)
    if i < node_count:
        if flag_mode == 1 and i == 0 and lane == 0:
            flag[0] = 0
        acc, n, off = limit_strain_part(i, lane, lanes, x_in, edges, rest, lo, hi, inv_mass, node_edge_start,
                                        node_edge, use_tethers, tether_slot, tether_len, pin_target, tol)
        if flag_mode == 2 and off != 0:
            flag[0] = 1
    acc = lane_sum_vec3(acc, lanes)  # (every lane of the warp, also those past the last node)
    n = lane_sum_float(n, lanes)
    if lane == 0 and i < node_count:
        limit_strain_finish(i, acc, n, x_in, relax, use_tethers, tether_slot, tether_len, pin_target, x_out)


@wp.kernel
def copy_if(src: wp.array(dtype=wp.vec3), active: wp.array(dtype=wp.int32), dst: wp.array(dtype=wp.vec3)):
    """dst = src unless active[0] == 0."""
    i = wp.tid()
    if active[0] == 0:
        return
    dst[i] = src[i]


def node_edge_csr(n_nodes: int, edges: np.ndarray):
    """(start int32[N + 1], edge int32[2E]): the edges of every node in increasing edge order."""
    E = len(edges)
    if E == 0:
        return np.zeros(n_nodes + 1, np.int32), np.zeros(0, np.int32)
    node = np.concatenate([edges[:, 0], edges[:, 1]]).astype(np.int64)
    eid = np.concatenate([np.arange(E), np.arange(E)])
    order = np.lexsort((eid, node))
    start = np.zeros(n_nodes + 1, np.int64)
    np.add.at(start, node + 1, 1)
    return np.cumsum(start).astype(np.int32), eid[order].astype(np.int32)


class StrainLimiter:
    """Preallocated buffers of the strain-limiting passes of a ClothSolver (no allocation per substep).

    Args:
        cs: the ClothSolver (edges, edge_rest/compress/stretch, node_inv_mass_scale, tethers, pins).
        iterations: most passes per substep [count] (0 = off, and then no tethers either).
        relax: over-relaxation of the averaged corrections [-].

    The first PREFIX passes always run; the rest run only when the last of them still found an
    edge off its limits by more than TOL x its rest length (a device flag and
    device_loops.run_if, no host read). Below that every later pass would move nodes by less
    than TOL x the rest length only (float32 rounding of the edge lengths alone is ~1e-5 of a
    1 cm edge at 1 m from the origin), so a cloth whose edges are all within their limits
    pays PREFIX passes instead of `iterations`.
    """

    PREFIX = 2
    """Passes before the check [count]."""
    TOL = 1.0e-4
    """Largest violation of an edge's limits, as a fraction of its rest length, that lets the
    remaining passes be skipped [-]."""

    def __init__(self, cs, iterations: int, relax: float, device, persistent: bool = False, barrier=None,
                 lanes: int = 1):
        self.cs = cs
        self.iterations = int(iterations)
        self.relax = float(relax)
        self.device = d = device
        start, edge = node_edge_csr(cs.node_count, cs.edges)
        self.node_edge_start = wp.array(start, dtype=wp.int32, device=d)
        """CSR offsets of the incident edges of each node [index], shape [N + 1], int32."""
        self.node_edge = wp.array(edge, dtype=wp.int32, device=d)
        """Incident edge ids, increasing per node [index], shape [2E], int32."""
        self.x_tmp = wp.zeros(cs.node_count, dtype=wp.vec3, device=d)
        """Second position buffer of the passes [m], shape [N], vec3."""
        self.more = wp.zeros(1, dtype=wp.int32, device=d)
        """1 when the last of the first PREFIX passes found an edge off its limits by more than
        TOL (the remaining passes run), else 0 [-], shape [1], int32."""
        self.prefix = min(self.PREFIX, self.iterations)
        self._on = wp.ones(1, dtype=wp.int32, device=d)
        """Constant 1: the `active` flag of the passes that always run, shape [1], int32."""
        self.laned = use_laned(lanes)
        """Passes as limit_strain_laned (cloth_solver.gather_lanes auto or > 1), else limit_strain_gather."""
        self.lanes = device_lanes(lanes, d, count=cs.node_count)
        """Threads per node of limit_strain_laned (cloth_solver.gather_lanes on a GPU; 1 on the
        CPU, where the laned kernel is the one-thread pass bit for bit)."""
        self.persistent = bool(persistent)
        """All passes in one persistent launch (limit_strain_persistent;
        cloth_solver.persistent_loops), else one launch per pass."""
        self.barrier = (barrier if barrier is not None else GridBarrier(d)) if self.persistent else None
        """Counter and failure word of the persistent launch (solver/grid_barrier.py), or None."""
        assert self.PREFIX >= 2  # the first prefix pass clears `more`, the last one sets it

    def passes_last_substep(self) -> int:
        """Passes run in the last substep [count] (reads the device)."""
        if self.iterations <= self.prefix:
            return self.iterations
        return self.prefix + (self.iterations - self.prefix) * int(self.more.numpy()[0])

    def _passes(self, x, first: int, count: int, flag_last: bool, active=None):
        """`count` passes from x back into x (a copy when count is odd); pass `first` applies
        the tethers; no-ops when active[0] == 0."""
        cs = self.cs
        active = self._on if active is None else active
        bufs = (x, self.x_tmp)
        tethers = int(cs.tether_count > 0)
        for k in range(count):
            mode = 0
            if flag_last and k == count - 1:
                mode = 2
            elif flag_last and k == 0:
                mode = 1
            inputs = [bufs[k % 2], cs.edge_indices, cs.edge_rest, cs.edge_compress, cs.edge_stretch,
                      cs.node_inv_mass_scale, self.node_edge_start, self.node_edge, self.relax,
                      tethers if first + k == 0 else 0, cs.node_tether_slot, cs.node_tether_length,
                      cs.pin_target, self.TOL, mode, self.more, active]
            if self.laned:
                wp.launch(limit_strain_laned, dim=laned_dim(cs.node_count, self.lanes), device=self.device,
                          block_dim=cs.node_block_dim, inputs=inputs + [cs.node_count, self.lanes],
                          outputs=[bufs[(k + 1) % 2]])
            else:
                wp.launch(limit_strain_gather, dim=cs.node_count, device=self.device, block_dim=cs.node_block_dim,
                          inputs=inputs, outputs=[bufs[(k + 1) % 2]])
        if count % 2:
            wp.launch(copy_if, dim=cs.node_count, device=self.device, inputs=[self.x_tmp, active], outputs=[x])

    def apply(self, x):
        """Tethers and up to `iterations` strain-limiting passes on x ([m], vec3[N], in place)."""
        cs = self.cs
        if self.iterations <= 0 or cs.node_count == 0:
            return
        rest = self.iterations - self.prefix
        if self.persistent:
            b = self.barrier
            b.arm()
            wp.launch(limit_strain_persistent, dim=b.threads, device=self.device, block_dim=PERSISTENT_BLOCK,
                      inputs=[x, self.x_tmp, self.prefix, rest, b.threads, b.blocks, cs.node_count, cs.edge_indices,
                              cs.edge_rest, cs.edge_compress, cs.edge_stretch, cs.node_inv_mass_scale,
                              self.node_edge_start, self.node_edge, self.relax, int(cs.tether_count > 0),
                              cs.node_tether_slot, cs.node_tether_length, cs.pin_target, self.TOL, self.more,
                              b.counter, b.fail])
            return
        self._passes(x, 0, self.prefix, rest > 0)
        if rest > 0:
            from .device_loops import run_if

            run_if(self.more, self._passes, x=x, first=self.prefix, count=rest, flag_last=False, active=self.more)
