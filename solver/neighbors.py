"""Device-side, count-aware uniform grid for fixed-radius neighbour search.

A particle at x lies in cell c = floor(x / cell_size) (cell_size = the largest support radius
h_max); the cell coordinates are hashed into a power-of-two table, particles are sorted by
hash with `wp.utils.radix_sort_pairs` and each table slot gets its [start, end) range in the
sorted order. A query visits the 27 cells around the query point (125 of half the size with `reach=2`); because two cells can share
a hash slot, every candidate's own cell is compared with the visited cell so no particle is
seen twice.

The active count lives on the device (`count` int32[1]): particles with index >= count[0]
get the sentinel key (the table size) and sort to the end, so building never needs a host
round trip (the sort always runs over the full capacity).

`UniformGrid.sort_spatial` sorts the points by the Z-order (Morton) code of their cell instead
of its hash: the order `LiquidSolver.reorder_by_cell` permutes the particles into, so that
particles close in space sit close in memory (issue 7).

`build_neighbor_list` writes explicit neighbour lists (at most `max_neighbors` per particle),
used by every DFSPH kernel of one step, column-major (`list[k * capacity + i]`) so the
reads of a warp of consecutive particles are coalesced. Pairs use the symmetric support
h_ij = (h_i + h_j) / 2 (Adams et al. 2007) and are neighbours when |x_i - x_j| < h_ij.
"""

from __future__ import annotations

import numpy as np
import warp as wp
from .build_options import module_options
from .determinism import is_deterministic
from .lanes import lane_scan_exclusive_int, lane_sum_int, laned_dim

wp.set_module_options(module_options("sph"))  # forward-only kernels; fast math per WICK_FAST_MATH

COOP_LANES = 32
"""Lanes (threads, one warp) per query of the cooperative grid walks: `build_neighbor_list_coop`
here and the coupler's `*_coop` kernels (`launch_walk`)."""

LAUNCH_BLOCK_DIMS = (COOP_LANES,)
"""Block sizes other than Warp's 256 that kernels of this module are launched with:
build_neighbor_list_coop; `wick bench --precompile-cuda` builds these variants too."""

__all__ = ["GridView", "UniformGrid", "NeighborList", "grid_cell", "grid_hash", "grid_near", "cell_morton", "list_near",
           "launch_listed_walk", "LISTED_BLOCKS",
           "build_neighbor_list", "build_neighbor_list_fine", "reach_cell", "MORTON_BITS"]

MORTON_BITS = 10
"""Bits per axis of the cell Morton code (`cell_morton`): cell coordinates wrap every
2^10 = 1024 cells, which only loosens the locality at the seams [count]."""


@wp.struct
class GridView:
    """What a kernel needs to query a built grid."""

    cell_start: wp.array(dtype=wp.int32)
    """First sorted slot of each hash bucket, int32[table_size]."""
    cell_end: wp.array(dtype=wp.int32)
    """One past the last sorted slot of each hash bucket, int32[table_size]."""
    sorted_index: wp.array(dtype=wp.int32)
    """Particle index at each sorted slot, int32[2 capacity] (first `capacity` used)."""
    inv_cell_size: float
    """1 / cell size [1/m]."""
    mask: int
    """table_size - 1 (table size is a power of two)."""
    near: wp.array(dtype=wp.int32)
    """With `UniformGrid(dilate=True)`: near[b] = 1 where some point lies within one cell (the
    27 around) of a cell of bucket b, int32[table_size]; else one element, 1 (`grid_near`)."""
    rows: int
    """1 where each bucket's slots directly follow the previous bucket's (the counting sort:
    cell_end[b] == cell_start[b + 1]), so the three cells of a row of a 27-cell walk, which
    `grid_hash` puts in consecutive buckets inside one brick, are one slot range (`_row_slots`);
    0 after the radix sort (empty buckets are 0..0 there)."""
    sorted_xh: wp.array(dtype=wp.vec4)
    """With `UniformGrid(sorted_points=True)`: (x, h) of the point at each sorted slot
    [m, m], vec4[capacity] (`build` with the supports h): a walk over a cell reads its
    candidates' positions in slot order, one load each, and the index only for the ones it
    keeps; else one element (never read)."""
    reach: int
    """Cells a walk visits on each side of the query's cell [count]: 1 for cells of the largest
    support (the 27 around), 2 for cells of half of it (`UniformGrid(reach=2)`,
    LiquidParams.fine_cells: the 125 around, as 25 rows of 5 with `rows`)."""


@wp.func
def grid_cell(x: wp.vec3, inv_cell_size: float):
    return wp.vec3i(int(wp.floor(x[0] * inv_cell_size)),
                    int(wp.floor(x[1] * inv_cell_size)),
                    int(wp.floor(x[2] * inv_cell_size)))


@wp.func
def neighbor_cell(c: wp.vec3i, k: int):
    """Cell k (0..26) of the 3 x 3 x 3 block around cell c, x fastest, then y, then z (the
    order of three nested loops over dz, dy, dx in -1..1)."""
    return wp.vec3i(c[0] + k % 3 - 1, c[1] + (k // 3) % 3 - 1, c[2] + k // 9 - 1)


@wp.func
def reach_cell(c: wp.vec3i, k: int, r: int):
    """Cell k (0 .. (2r + 1)^3 - 1) of the block of (2r + 1)^3 cells around cell c, x fastest,
    then y, then z (three nested loops over dz, dy, dx in -r .. r); r = 1 is `neighbor_cell`."""
    w = 2 * r + 1
    return wp.vec3i(c[0] + k % w - r, c[1] + (k // w) % w - r, c[2] + k // (w * w) - r)


@wp.func
def grid_near(grid: GridView, c: wp.vec3i):
    """May a grid point lie in one of the 27 cells around cell c (the (2 reach + 1)^3 of the
    grid's walk)? False only where none does
    (exact: a walk over those cells would find nothing), true also where another cell of the
    same hash bucket has points near it; always true for a grid built without `dilate`. A
    walk from a query far from every point then reads one word instead of 27 buckets."""
    if grid.near.shape[0] <= 1:
        return True
    return grid.near[grid_hash(c, grid.mask)] != 0


@wp.func
def same_cell(x: wp.vec3, cc: wp.vec3i, inv_cell_size: float):
    """Is point x in cell cc? A hash bucket holds every cell that hashes to it: a walk keeps
    only the points of the cell it asked for."""
    ci = grid_cell(x, inv_cell_size)
    return ci[0] == cc[0] and ci[1] == cc[1] and ci[2] == cc[2]


_FMIX_C1 = wp.constant(wp.uint32(0x85EBCA6B))
_FMIX_C2 = wp.constant(wp.uint32(0xC2B2AE35))
"""MurmurHash3 fmix32 multipliers (above 2^31: uint32 constants, not int literals)."""


ROW_BITS = wp.constant(3)
"""log2 of the cells of a brick along x (`grid_hash`) [count]."""
ROW_MASK = wp.constant(7)
"""The cell's x within its brick: c_x & ROW_MASK [count]."""


@wp.func
def grid_hash(c: wp.vec3i, mask: int):
    """Bucket of cell c. The cells come in bricks of 2^ROW_BITS = 8 along x: the brick
    (c_x >> 3, c_y, c_z) is hashed (its primes summed mod 2^32, then MurmurHash3's 32-bit
    finaliser, fmix32) to a group of 8 consecutive buckets, and the cell takes the bucket
    c_x & 7 of its group (masked to the table). So the three cells c_x - 1, c_x, c_x + 1 of a
    walk's row take three consecutive buckets, unless the row crosses a brick's edge (c_x & 7
    = 0 or 7), and after the counting sort they are one range of slots (`_row_slots`: two
    lookups for such a row, four across a brick's edge, against six cell by cell). The bricks
    spread as well as the cells did (the same load per group of buckets as per bucket: a
    27-cell walk of fig1_full's block visits 198.7 slots against 198.3 with the cells hashed
    one by one).

    The XOR form of Teschner et al. 2003 (x p1 ^ y p2 ^ z p3) maps distinct cells to the same
    32-bit value: the 3,481 cells of fig1_full's flat 1.2 m sheet of pore particles gave 2,949
    values and 2,479 buckets, so a grid walk near the cloth visited 1.8x the pores of its 27
    cells (1.3x the particles of a liquid block). Summed and mixed, the sheet's cells take
    3,393 buckets and the walks 1.14x / 1.04x (tests/test_neighbors_hash.py)."""
    bx = c[0] >> ROW_BITS
    h = wp.uint32(bx) * wp.uint32(73856093) + wp.uint32(c[1]) * wp.uint32(19349663) + wp.uint32(
        c[2]) * wp.uint32(83492791)
    h = h ^ (h >> wp.uint32(16))
    h = h * _FMIX_C1
    h = h ^ (h >> wp.uint32(13))
    h = h * _FMIX_C2
    h = h ^ (h >> wp.uint32(16))
    return int(((h << wp.uint32(ROW_BITS)) | wp.uint32(c[0] & ROW_MASK)) & wp.uint32(mask))


@wp.func
def _spread_bits10(v: int):
    """Bits 0..9 of v moved to bits 0, 3, 6, ..., 27 (the Morton interleave of one axis)."""
    n = v & 0x3FF
    n = (n | (n << 16)) & 0x030000FF
    n = (n | (n << 8)) & 0x0300F00F
    n = (n | (n << 4)) & 0x030C30C3
    n = (n | (n << 2)) & 0x09249249
    return n


@wp.func
def cell_morton(c: wp.vec3i):
    """Z-order (Morton) code of a cell, 30 bits: the low MORTON_BITS bits of each coordinate
    interleaved (x lowest). Cells close in space get close codes (a cube of 2^k cells is
    one contiguous code range), unlike `grid_hash`, which scatters neighbouring cells."""
    return _spread_bits10(c[0]) | (_spread_bits10(c[1]) << 1) | (_spread_bits10(c[2]) << 2)


@wp.kernel
def _compute_morton_keys(
    x: wp.array(dtype=wp.vec3),
    count: wp.array(dtype=wp.int32),
    inv_cell_size: float,
    sentinel: int,
    keys: wp.array(dtype=wp.int32),
    values: wp.array(dtype=wp.int32),
):
    tid = wp.tid()
    if tid < count[0]:
        keys[tid] = cell_morton(grid_cell(x[tid], inv_cell_size))
    else:
        keys[tid] = sentinel
    values[tid] = tid


@wp.kernel
def _compute_keys(
    x: wp.array(dtype=wp.vec3),
    count: wp.array(dtype=wp.int32),
    inv_cell_size: float,
    mask: int,
    sentinel: int,
    keys: wp.array(dtype=wp.int32),
    values: wp.array(dtype=wp.int32),
):
    tid = wp.tid()
    if tid < count[0]:
        keys[tid] = grid_hash(grid_cell(x[tid], inv_cell_size), mask)
    else:
        keys[tid] = sentinel
    values[tid] = tid


@wp.kernel
def _count_cells(
    x: wp.array(dtype=wp.vec3),
    count: wp.array(dtype=wp.int32),
    inv_cell_size: float,
    mask: int,
    keys: wp.array(dtype=wp.int32),
    slot: wp.array(dtype=wp.int32),
    cell_count: wp.array(dtype=wp.int32),
):
    """Counting sort, pass 1 (UniformGrid.build): each active point's bucket keys[i] and its
    rank slot[i] among the bucket's points (an atomic increment of cell_count[bucket])."""
    tid = wp.tid()
    if tid >= count[0]:
        return
    k = grid_hash(grid_cell(x[tid], inv_cell_size), mask)
    keys[tid] = k
    slot[tid] = wp.atomic_add(cell_count, k, 1)


@wp.kernel
def _scatter_cells(
    keys: wp.array(dtype=wp.int32),
    slot: wp.array(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    n: int,
    table_size: int,
    cell_start: wp.array(dtype=wp.int32),
    cell_count: wp.array(dtype=wp.int32),
    x: wp.array(dtype=wp.vec3),
    h: wp.array(dtype=wp.float32),
    with_points: int,
    sorted_index: wp.array(dtype=wp.int32),
    cell_end: wp.array(dtype=wp.int32),
    sorted_xh: wp.array(dtype=wp.vec4),
):
    """Counting sort, pass 2: point i to its bucket's slots (cell_start = the exclusive scan of
    cell_count), and cell_end = cell_start + cell_count for every bucket (one launch over
    max(n, table_size) threads); with_points != 0: sorted_xh at the slot = (x_i, h_i)."""
    tid = wp.tid()
    if tid < table_size:
        cell_end[tid] = cell_start[tid] + cell_count[tid]
    if tid < n and tid < count[0]:
        dst = cell_start[keys[tid]] + slot[tid]
        sorted_index[dst] = tid
        if with_points != 0:
            xi = x[tid]
            sorted_xh[dst] = wp.vec4(xi[0], xi[1], xi[2], h[tid])


@wp.kernel
def _gather_sorted_points(
    sorted_index: wp.array(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    x: wp.array(dtype=wp.vec3),
    h: wp.array(dtype=wp.float32),
    sorted_xh: wp.array(dtype=wp.vec4),
):
    """sorted_xh[s] = (x_j, h_j) of the point j at sorted slot s < count[0] (after the radix
    sort, whose slots hold the active points first)."""
    s = wp.tid()
    if s >= count[0]:
        return
    j = sorted_index[s]
    xj = x[j]
    sorted_xh[s] = wp.vec4(xj[0], xj[1], xj[2], h[j])


@wp.kernel
def _mark_near(x: wp.array(dtype=wp.vec3), count: wp.array(dtype=wp.int32), inv_cell_size: float, mask: int,
               reach: int, near: wp.array(dtype=wp.int32)):
    """near[bucket] = 1 for the 27 cells around each active point's cell (UniformGrid dilate;
    the (2 reach + 1)^3 with a reach of 2)."""
    tid = wp.tid()
    if tid >= count[0]:
        return
    c = grid_cell(x[tid], inv_cell_size)
    if reach == 1:
        for nb in range(27):
            near[grid_hash(neighbor_cell(c, nb), mask)] = 1
    else:
        w = 2 * reach + 1
        for nb in range(w * w * w):
            near[grid_hash(reach_cell(c, nb, reach), mask)] = 1


@wp.kernel
def _clear_cells(cell_start: wp.array(dtype=wp.int32), cell_end: wp.array(dtype=wp.int32)):
    tid = wp.tid()
    cell_start[tid] = 0
    cell_end[tid] = 0


@wp.kernel
def _find_cell_bounds(
    keys: wp.array(dtype=wp.int32),
    n: int,
    sentinel: int,
    cell_start: wp.array(dtype=wp.int32),
    cell_end: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    k = keys[i]
    if k == sentinel:
        return
    if i == 0:
        cell_start[k] = i
    elif keys[i - 1] != k:
        cell_start[k] = i
    if i == n - 1:
        cell_end[k] = i + 1
    elif keys[i + 1] != k:
        cell_end[k] = i + 1


class UniformGrid:
    """Hashed uniform grid over up to `capacity` points (active ones: index < count[0])."""

    def __init__(self, capacity: int, cell_size: float, device=None, table_size: int | None = None,
                 dilate: bool = False, counting: bool | None = None, sorted_points: bool = False,
                 row_walks: bool = True, reach: int = 1):
        self.device = wp.get_device(device)
        self.capacity = int(max(1, capacity))
        """Maximum number of points [count]."""
        if int(reach) not in (1, 2):
            raise ValueError(f"UniformGrid: reach must be 1 or 2 cells, got {reach}")
        self.reach = int(reach)
        """Cells a query walks on each side of its own [count]: 1 (cell_size = the largest
        support radius, the 27 cells around) or 2 (cell_size = half of it, the 125 around:
        about 60 % of the candidates of the 27 larger cells for a query, in 25 rows of 5)."""
        self.cell_size = float(cell_size)
        """Cell edge length [m]: the largest support radius / reach."""
        if table_size is None:
            table_size = 1 << int(np.ceil(np.log2(max(64, 2 * self.capacity))))
        if table_size & (table_size - 1):
            raise ValueError("UniformGrid: table_size must be a power of two")
        self.table_size = int(table_size)
        """Number of hash buckets (power of two) [count]."""
        d = self.device
        self.keys = wp.zeros(2 * self.capacity, dtype=wp.int32, device=d)
        """Hash key of each sorted slot, int32[2 capacity] (radix sort scratch included)."""
        self.sorted_index = wp.zeros(2 * self.capacity, dtype=wp.int32, device=d)
        """Point index of each sorted slot, int32[2 capacity]: the order by cell hash after
        `build` (one cell contiguous, neighbouring cells scattered), the Z-order of the cells
        after `sort_spatial` (what per-particle data is reordered by)."""
        self.cell_start = wp.zeros(self.table_size, dtype=wp.int32, device=d)
        """First sorted slot of each bucket, int32[table_size]."""
        self.cell_end = wp.zeros(self.table_size, dtype=wp.int32, device=d)
        """One past the last sorted slot of each bucket, int32[table_size]."""
        self._end_bit = int(np.ceil(np.log2(self.table_size + 1))) + 1
        if counting is None:  # (Warp's deterministic atomics leave int atomics alone: radix there)
            counting = not is_deterministic(_count_cells)
        self.counting = bool(counting)
        """`build` sorts by a counting sort (an atomic count per bucket, a scan, a scatter:
        five launches) instead of a radix sort (about fifteen). On the CPU the launches run in
        thread order, so the buckets hold their points in index order, as after the stable radix
        sort: the same grid, bit for bit. On a GPU the order inside a bucket follows the
        atomics (the same points, another order: sums over neighbours may round differently),
        so `shot.deterministic` keeps the radix sort."""
        if self.counting:
            self.slot = self.keys[self.capacity:]
            """Rank of each point in its bucket, int32[capacity] (counting sort): the second
            half of `keys`, the radix sort's scratch (no memory of its own)."""
            self.cell_count = self.cell_end
            """Points per bucket, int32[table_size] (counting sort): `cell_end` itself, which
            the scatter turns into cell_start + count in place (each bucket by one thread)."""
            self._scan_temp = None
            if d.is_cuda:
                size = wp.utils.array_scan_temp_storage_size(self.table_size, wp.int32, device=d)
                self._scan_temp = wp.empty(max(1, int(size)), dtype=wp.uint8, device=d)
                """CUB's scratch of the scan, made once (no allocation in the step)."""
        self.dilate = bool(dilate)
        """`build` also marks the buckets near the points (`near`, `grid_near`)."""
        self.near = wp.zeros(self.table_size if self.dilate else 1, dtype=wp.int32, device=d)
        """Buckets with a point within one cell of one of their cells, int32[table_size] with
        `dilate`; one element (1: every bucket may be near) without."""
        if not self.dilate:
            self.near.fill_(1)
        self.sorted_points = bool(sorted_points)
        """`build` (given the supports h) also writes each slot's (x, h) (`sorted_xh`)."""
        self.sorted_xh = wp.zeros(self.capacity if self.sorted_points else 1, dtype=wp.vec4, device=d)
        """(x, h) of the point at each sorted slot [m, m], vec4[capacity] with `sorted_points`
        (GridView.sorted_xh); else one element. 16 bytes per point."""
        self._no_h = wp.zeros(1, dtype=wp.float32, device=d)
        """Stand-in for the supports of a build without sorted points (never read)."""
        self.points_fresh = False
        """The last `build` wrote `sorted_xh` (the neighbour lists read it only then)."""
        self.row_walks = bool(row_walks) and self.counting and self.table_size > 7
        """The list builds read each row of three cells inside a brick of `grid_hash` as one
        range of slots (GridView.rows; LiquidParams.row_walks): only after the counting sort,
        whose buckets' slots follow each other."""

    @property
    def view(self) -> GridView:
        g = GridView()
        g.cell_start = self.cell_start
        g.cell_end = self.cell_end
        g.sorted_index = self.sorted_index
        g.inv_cell_size = 1.0 / self.cell_size
        g.mask = self.table_size - 1
        g.rows = 1 if self.row_walks else 0
        g.near = self.near
        g.sorted_xh = self.sorted_xh
        g.reach = self.reach
        return g

    def build(self, x: wp.array, count: wp.array, h: wp.array | None = None):
        """Sort points x (vec3, length >= capacity) with active count count[0] (device). With
        `sorted_points` and the supports h (float32, length >= capacity) [m], also each
        slot's (x, h) in `sorted_xh` (in the counting sort's scatter, or one gather after the
        radix sort)."""
        d = self.device
        n = self.capacity
        points = self.sorted_points and h is not None
        self.points_fresh = points
        if self.counting:
            self.cell_count.zero_()
            wp.launch(_count_cells, dim=n, inputs=[x, count, 1.0 / self.cell_size, self.table_size - 1],
                      outputs=[self.keys, self.slot, self.cell_count], device=d)
            wp.utils.array_scan(self.cell_count, self.cell_start, inclusive=False, temp_storage=self._scan_temp)
            wp.launch(_scatter_cells, dim=max(n, self.table_size),
                      inputs=[self.keys, self.slot, count, n, self.table_size, self.cell_start, self.cell_count,
                              x, h if points else self._no_h, 1 if points else 0],
                      outputs=[self.sorted_index, self.cell_end, self.sorted_xh], device=d)
        else:
            wp.launch(_compute_keys, dim=n,
                      inputs=[x, count, 1.0 / self.cell_size, self.table_size - 1, self.table_size],
                      outputs=[self.keys, self.sorted_index], device=d)
            wp.utils.radix_sort_pairs(self.keys, self.sorted_index, n, 0, self._end_bit)
            wp.launch(_clear_cells, dim=self.table_size, inputs=[self.cell_start, self.cell_end], device=d)
            wp.launch(_find_cell_bounds, dim=n,
                      inputs=[self.keys, n, self.table_size], outputs=[self.cell_start, self.cell_end],
                      device=d)
            if points:
                wp.launch(_gather_sorted_points, dim=n, inputs=[self.sorted_index, count, x, h],
                          outputs=[self.sorted_xh], device=d)
        if self.dilate:
            self.near.zero_()
            wp.launch(_mark_near, dim=n, inputs=[x, count, 1.0 / self.cell_size, self.table_size - 1, self.reach],
                      outputs=[self.near], device=d)

    def sort_spatial(self, x: wp.array, count: wp.array):
        """A spatially coherent order of the points, for reordering per-point data (issue 7).

        Writes `sorted_index[k]`, k < count[0]: the point indices sorted by the Z-order
        (Morton) code of their cell (`cell_morton`, cells of `cell_size` x `reach`, the support; ties keep index
        order: the radix sort is stable), and `keys[k]` their codes; inactive points
        (index >= count[0]) get the sentinel 2^30 and sort to the end. Two launches (keys,
        radix sort over the capacity), no host read, no allocation: capturable.

        It reuses the grid's sort buffers, so afterwards `cell_start` / `cell_end` no longer
        match `sorted_index`: call `build` before the next query. (The hashed order of
        `build` is not coherent across cells: neighbouring cells land in unrelated buckets.)"""
        d = self.device
        n = self.capacity
        sentinel = 1 << (3 * MORTON_BITS)
        # (cells of the support, cell_size * reach: the same order with either reach)
        wp.launch(_compute_morton_keys, dim=n, inputs=[x, count, 1.0 / (self.cell_size * self.reach), sentinel],
                  outputs=[self.keys, self.sorted_index], device=d)
        wp.utils.radix_sort_pairs(self.keys, self.sorted_index, n, 0, 3 * MORTON_BITS + 1)


@wp.func
def _list_slots(i: int, xi: wp.vec3, hi: float, a0: int, a1: int, p0: int, p1: int, cx0: int, cx1: int, cy: int,
                cz: int, grid: GridView, px: wp.array(dtype=wp.vec3), ph: wp.array(dtype=wp.float32),
                pxh: wp.array(dtype=wp.vec4), packed: int, exclude_self: int, write: int, n: int,
                max_neighbors: int, stride: int, out_list: wp.array(dtype=wp.int32)):
    """The grid points at the sorted slots a0 .. a1 - 1, then p0 .. p1 - 1 (one loop), that lie
    in the cells (cx0 .. cx1, cy, cz) and within (h_i + h_j) / 2 of x_i: returns n + their
    number; with write != 0 the k-th of them goes to out_list[(n + k) * stride + i] while
    n + k < max_neighbors. A slot of another cell sharing these hash buckets is skipped. The
    points are px / ph; with packed == 1 pxh = (x, h) (one 128-bit load per candidate instead
    of four); with packed == 2 the grid's own sorted_xh, read in slot order, and a candidate's
    index only when it is kept (one load per candidate and no dependent one). The same tests
    in the same order, so the same lists."""
    na = a1 - a0
    for k in range(na + p1 - p0):
        s = a0 + k
        if k >= na:
            s = p0 + k - na
        j = int(-1)
        q = wp.vec4(0.0)
        if packed == 2:
            q = grid.sorted_xh[s]
        else:
            j = grid.sorted_index[s]
            if exclude_self != 0 and j == i:
                continue
            if packed != 0:
                q = pxh[j]
            else:
                xp = px[j]
                q = wp.vec4(xp[0], xp[1], xp[2], 0.0)
        xj = wp.vec3(q[0], q[1], q[2])
        cj = grid_cell(xj, grid.inv_cell_size)
        if cj[1] != cy or cj[2] != cz or cj[0] < cx0 or cj[0] > cx1:
            continue  # another cell sharing these hash buckets
        hj = q[3]
        if packed == 0:
            hj = ph[j]
        hij = 0.5 * (hi + hj)
        if wp.length_sq(xi - xj) < hij * hij:
            if packed == 2:
                j = grid.sorted_index[s]
                if exclude_self != 0 and j == i:
                    continue
            if write != 0 and n < max_neighbors:
                out_list[n * stride + i] = j
            n += 1
    return n


@wp.func
def _list_cell(i: int, xi: wp.vec3, hi: float, cc: wp.vec3i, grid: GridView, px: wp.array(dtype=wp.vec3),
               ph: wp.array(dtype=wp.float32), pxh: wp.array(dtype=wp.vec4), packed: int, exclude_self: int,
               write: int, n: int, max_neighbors: int, stride: int, out_list: wp.array(dtype=wp.int32)):
    """`_list_slots` over the bucket of cell cc, keeping the points of cc (the cooperative and
    laned builds, which walk cell by cell)."""
    b = grid_hash(cc, grid.mask)
    return _list_slots(i, xi, hi, grid.cell_start[b], grid.cell_end[b], 0, 0, cc[0], cc[0], cc[1], cc[2], grid, px,
                       ph, pxh, packed, exclude_self, write, n, max_neighbors, stride, out_list)


@wp.func
def _row_slots(c: wp.vec3i, grid: GridView):
    """The slot ranges (a0, a1, p0, p1) of the row of cells c_x - 1 .. c_x + 1 (at c_y, c_z) of
    a grid whose buckets are contiguous (`GridView.rows`). `grid_hash` puts the cells of a brick
    of 8 along x in consecutive buckets, so the row is one range when it lies inside one brick
    (0 < c_x & 7 < 7; p0 = p1) and two when it crosses a brick's edge: 2 or 4 lookups instead
    of 6. `_list_slots` over them finds the points of three `_list_cell` walks from c_x - 1 to
    c_x + 1, in the same order."""
    lx = c[0] & ROW_MASK
    b = grid_hash(wp.vec3i(c[0] - 1, c[1], c[2]), grid.mask)
    a0 = grid.cell_start[b]
    a1 = int(0)
    p0 = int(0)
    p1 = int(0)
    if lx == 0:  # c_x - 1 ends its brick; c_x, c_x + 1 begin the next
        a1 = grid.cell_end[b]
        b2 = grid_hash(c, grid.mask)
        p0 = grid.cell_start[b2]
        p1 = grid.cell_end[b2 + 1]
    elif lx == ROW_MASK:  # c_x + 1 begins the next brick
        a1 = grid.cell_end[b + 1]
        b2 = grid_hash(wp.vec3i(c[0] + 1, c[1], c[2]), grid.mask)
        p0 = grid.cell_start[b2]
        p1 = grid.cell_end[b2]
    else:
        a1 = grid.cell_end[b + 2]
    return a0, a1, p0, p1


@wp.func
def _row_slots_wide(c: wp.vec3i, r: int, grid: GridView):
    """The slot ranges (a0, a1, p0, p1) of the row of cells c_x - r .. c_x + r (at c_y, c_z;
    r < 8) of a grid whose buckets are contiguous (`GridView.rows`): `_row_slots` for any reach.
    From its first cell x0 = c_x - r to the end of x0's brick of 8 (x0 | 7) it is one range of
    consecutive buckets; the rest, if the row crosses the brick's edge, a second one from the
    next brick's first cell. A row of 5 (reach 2) is one range in 4 of the 8 places in a brick,
    two in the others."""
    x0 = c[0] - r
    x1 = c[0] + r
    e = x0 | ROW_MASK  # (the last cell of x0's brick; two's complement: also for x0 < 0)
    b = grid_hash(wp.vec3i(x0, c[1], c[2]), grid.mask)
    a0 = grid.cell_start[b]
    a1 = int(0)
    p0 = int(0)
    p1 = int(0)
    if x1 <= e:
        a1 = grid.cell_end[b + x1 - x0]
    else:
        a1 = grid.cell_end[b + e - x0]
        b2 = grid_hash(wp.vec3i(e + 1, c[1], c[2]), grid.mask)
        p0 = grid.cell_start[b2]
        p1 = grid.cell_end[b2 + x1 - e - 1]
    return a0, a1, p0, p1


@wp.kernel
def build_neighbor_list_fine(
    qx: wp.array(dtype=wp.vec3),
    qh: wp.array(dtype=wp.float32),
    qcount: wp.array(dtype=wp.int32),
    grid: GridView,
    px: wp.array(dtype=wp.vec3),
    ph: wp.array(dtype=wp.float32),
    pxh: wp.array(dtype=wp.vec4),
    packed: int,
    exclude_self: int,
    max_neighbors: int,
    stride: int,
    out_count: wp.array(dtype=wp.int32),
    out_list: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
):
    """`build_neighbor_list` over a grid of cells of half the largest support
    (`UniformGrid(reach=2)`, LiquidParams.fine_cells): the 125 cells around the query's cell,
    walked as 25 rows of 5 along x (`_row_slots_wide`: one or two slot ranges a row) after the
    counting sort, else cell by cell. The candidates are those of a box 2.5 supports wide
    instead of 3 (about 0.58 of them: (5/6)^3), found in more, shorter ranges. The same
    neighbours as the 27-cell build; their order in a list is that of the finer cells (x
    fastest, then y, then z), so sums over a list may round differently."""
    i = wp.tid()
    if i >= qcount[0]:
        return
    xi = qx[i]
    hi = qh[i]
    c = grid_cell(xi, grid.inv_cell_size)
    n = int(0)
    if not grid_near(grid, c):  # (a dilated grid: no point in the 125 cells, an empty list)
        out_count[i] = 0
        return
    if grid.rows != 0:
        for r in range(25):  # 25 rows along x (dz outer, dy inner: reach_cell's order)
            cr = wp.vec3i(c[0], c[1] + r % 5 - 2, c[2] + r // 5 - 2)
            a0, a1, p0, p1 = _row_slots_wide(cr, 2, grid)
            n = _list_slots(i, xi, hi, a0, a1, p0, p1, c[0] - 2, c[0] + 2, cr[1], cr[2], grid, px, ph, pxh, packed,
                            exclude_self, 1, n, max_neighbors, stride, out_list)
    else:
        for nb in range(125):
            cc = reach_cell(c, nb, 2)
            b = grid_hash(cc, grid.mask)
            n = _list_slots(i, xi, hi, grid.cell_start[b], grid.cell_end[b], 0, 0, cc[0], cc[0], cc[1], cc[2], grid,
                            px, ph, pxh, packed, exclude_self, 1, n, max_neighbors, stride, out_list)
    if n > max_neighbors:
        wp.atomic_max(overflow, 0, n)
    out_count[i] = wp.min(n, max_neighbors)


@wp.kernel
def build_neighbor_list(
    qx: wp.array(dtype=wp.vec3),
    qh: wp.array(dtype=wp.float32),
    qcount: wp.array(dtype=wp.int32),
    grid: GridView,
    px: wp.array(dtype=wp.vec3),
    ph: wp.array(dtype=wp.float32),
    pxh: wp.array(dtype=wp.vec4),
    packed: int,
    exclude_self: int,
    max_neighbors: int,
    stride: int,
    out_count: wp.array(dtype=wp.int32),
    out_list: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
):
    """For each query point i < qcount[0]: the grid points j with |x_i - x_j| < (h_i + h_j) / 2
    (points px / ph, or with packed != 0 the (x, h) words pxh).

    Writes out_count[i] (capped at max_neighbors) and out_list[k * stride + i] (k-th
    neighbour of i, in the order of the 27 cells (x fastest) and of the points in each cell,
    the cells walked as 9 rows along x (`_row_slots`: one slot range per row where it can);
    column-major so that threads i, i+1, ... touch consecutive words); overflow[0] receives the
    largest uncapped count seen (atomic max). A query far from every point of a dilated grid
    (`grid_near` false, `UniformGrid(dilate=True)`) reads one word and keeps an empty list, the
    same list. `build_neighbor_list_coop` builds the same lists with a block of lanes per
    query point."""
    i = wp.tid()
    if i >= qcount[0]:
        return
    xi = qx[i]
    hi = qh[i]
    c = grid_cell(xi, grid.inv_cell_size)
    n = int(0)
    if not grid_near(grid, c):  # (a dilated grid: no point in the 27 cells, an empty list)
        out_count[i] = 0
        return
    # (each walk one call deep from the kernel: nested walk functions measured 3x slower on an H200)
    if grid.rows != 0:
        for r in range(9):  # the 27 cells as 9 rows along x (dz outer, dy inner: neighbor_cell's order)
            cr = wp.vec3i(c[0], c[1] + r % 3 - 1, c[2] + r // 3 - 1)
            a0, a1, p0, p1 = _row_slots(cr, grid)
            n = _list_slots(i, xi, hi, a0, a1, p0, p1, c[0] - 1, c[0] + 1, cr[1], cr[2], grid, px, ph, pxh, packed,
                            exclude_self, 1, n, max_neighbors, stride, out_list)
    else:
        for nb in range(27):
            cc = neighbor_cell(c, nb)
            b = grid_hash(cc, grid.mask)
            n = _list_slots(i, xi, hi, grid.cell_start[b], grid.cell_end[b], 0, 0, cc[0], cc[0], cc[1], cc[2], grid,
                            px, ph, pxh, packed, exclude_self, 1, n, max_neighbors, stride, out_list)
    if n > max_neighbors:
        wp.atomic_max(overflow, 0, n)
    out_count[i] = wp.min(n, max_neighbors)


@wp.kernel
def build_neighbor_list_coop(
    qx: wp.array(dtype=wp.vec3),
    qh: wp.array(dtype=wp.float32),
    qcount: wp.array(dtype=wp.int32),
    grid: GridView,
    px: wp.array(dtype=wp.vec3),
    ph: wp.array(dtype=wp.float32),
    pxh: wp.array(dtype=wp.vec4),
    packed: int,
    exclude_self: int,
    max_neighbors: int,
    stride: int,
    out_count: wp.array(dtype=wp.int32),
    out_list: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
):
    """`build_neighbor_list` with one block of lanes per query point (wp.launch_tiled): lane l
    counts the neighbours in its own run of ceil(cells / B) consecutive cells (B = block_dim;
    one cell each for 27 cells and 32 lanes, four for the 125 of a grid of reach 2), an
    exclusive scan over the
    lanes (wp.tile_scan_exclusive) gives each lane where its neighbours start, and a second
    walk of the same cells writes them there. The lists are the same, in the same order, as
    build_neighbor_list's (lane l of 32 holds cell l alone; on the CPU B = 1 and one lane
    walks all 27). Two walks of one cell each instead of one walk of 27."""
    i, lane = wp.tid()
    if i >= qcount[0]:
        return
    xi = qx[i]
    hi = qh[i]
    c = grid_cell(xi, grid.inv_cell_size)
    R = grid.reach
    w = 2 * R + 1
    cells = w * w * w  # (27 cells; 125 with a reach of 2)
    # lane l walks its own run of consecutive cells (one cell each for 27 cells and 32 lanes),
    # so the scan over the lanes lists the neighbours in the cells' order
    per = (cells + wp.block_dim() - 1) // wp.block_dim()
    first = wp.min(cells, lane * per)
    last = wp.min(cells, first + per)
    cnt = int(0)
    for nb in range(first, last):
        cnt = _list_cell(i, xi, hi, reach_cell(c, nb, R), grid, px, ph, pxh, packed, exclude_self, 0, cnt,
                         max_neighbors, stride, out_list)
    t = wp.tile(cnt)
    n = wp.untile(wp.tile_scan_exclusive(t))
    total = wp.tile_sum(t)
    for nb in range(first, last):
        n = _list_cell(i, xi, hi, reach_cell(c, nb, R), grid, px, ph, pxh, packed, exclude_self, 1, n,
                       max_neighbors, stride, out_list)
    if lane == 0:
        m = total[0]
        if m > max_neighbors:
            wp.atomic_max(overflow, 0, m)
        out_count[i] = wp.min(m, max_neighbors)


@wp.kernel
def build_neighbor_list_laned(
    qx: wp.array(dtype=wp.vec3),
    qh: wp.array(dtype=wp.float32),
    qcount: wp.array(dtype=wp.int32),
    grid: GridView,
    px: wp.array(dtype=wp.vec3),
    ph: wp.array(dtype=wp.float32),
    pxh: wp.array(dtype=wp.vec4),
    packed: int,
    exclude_self: int,
    max_neighbors: int,
    stride: int,
    count: int,
    lanes: int,
    out_count: wp.array(dtype=wp.int32),
    out_list: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
):
    """`build_neighbor_list` with `lanes` threads of a warp per query point (solver/lanes.py;
    LiquidParams.list_lanes): lane l counts the neighbours in its own run of consecutive cells
    (cells l c .. l c + c - 1 of the 27, c = ceil(27 / lanes)), an exclusive scan over the lanes
    (warp shuffles) gives it where they start in the list, and a second walk of the same cells
    writes them there. The same lists in the same order as build_neighbor_list's, with each
    thread's chain of dependent loads 2 c cells long instead of 27 (on the CPU one lane walks
    all 27 twice)."""
    tid = wp.tid()
    i = tid // lanes
    lane = tid - i * lanes
    active = i < count
    if active:
        active = i < qcount[0]
    xi = wp.vec3(0.0)
    hi = float(0.0)
    c = wp.vec3i(0, 0, 0)
    R = grid.reach
    w = 2 * R + 1
    cells = w * w * w  # (27 cells; 125 with a reach of 2)
    per = (cells + lanes - 1) // lanes
    first = wp.min(cells, lane * per)
    last = wp.min(cells, first + per)
    cnt = int(0)
    if active:
        xi = qx[i]
        hi = qh[i]
        c = grid_cell(xi, grid.inv_cell_size)
        for nb in range(first, last):
            cnt = _list_cell(i, xi, hi, reach_cell(c, nb, R), grid, px, ph, pxh, packed, exclude_self, 0, cnt,
                             max_neighbors, stride, out_list)
    n = lane_scan_exclusive_int(cnt, lanes)
    total = lane_sum_int(cnt, lanes)
    if active:
        for nb in range(first, last):
            n = _list_cell(i, xi, hi, reach_cell(c, nb, R), grid, px, ph, pxh, packed, exclude_self, 1, n,
                           max_neighbors, stride, out_list)
        if lane == 0:
            if total > max_neighbors:
                wp.atomic_max(overflow, 0, total)
            out_count[i] = wp.min(total, max_neighbors)


@wp.kernel
def list_near(count: wp.array(dtype=wp.int32), x: wp.array(dtype=wp.vec3), grid: GridView,
              n_listed: wp.array(dtype=wp.int32), listed: wp.array(dtype=wp.int32)):
    """The queries i < count[0] whose 27 cells may hold a point of `grid` (`grid_near`), in
    `listed[0 : n_listed[0]]` (n_listed zeroed before). The order is that of the atomic adds
    and changes from run to run on the GPU; a walk over the list still gives each query the
    sums a walk over all of them gives, since what the walks write is per query (or a maximum
    or an integer count, the same in any order)."""
    i = wp.tid()
    if i >= count[0]:
        return
    if grid_near(grid, grid_cell(x[i], grid.inv_cell_size)):
        listed[wp.atomic_add(n_listed, 0, 1)] = i


LISTED_BLOCKS = 4096
"""Blocks of a walk over a list (`launch_listed_walk`): block b takes the listed queries b,
b + LISTED_BLOCKS, ... About one wave of 32-lane blocks on an H100 / H200 (132 SMs x at most 32
resident blocks each), and no block is scheduled for a query that is not listed."""


def launch_listed_walk(coop_kernel, capacity: int, inputs, n_listed, listed, device):
    """A cooperative grid walk over the listed queries only (`list_near`): `coop_kernel` with
    `inputs` and then (n_listed, listed, blocks), one block of COOP_LANES lanes taking every
    blocks-th listed query (wp.launch_tiled; on the CPU a block is one lane)."""
    blocks = int(max(1, min(capacity, LISTED_BLOCKS)))
    wp.launch_tiled(coop_kernel, dim=[blocks], inputs=list(inputs) + [n_listed, listed, blocks],
                    block_dim=COOP_LANES, device=device)


def launch_walk(kernel, coop_kernel, dim: int, inputs, cooperative: bool, device):
    """Launch a grid walk over `dim` queries: `kernel`, one thread per query, or with
    `cooperative` its `*_coop` twin, one block of COOP_LANES lanes per query
    (wp.launch_tiled; on the CPU a block is one lane, and the two give the same bits)."""
    if cooperative:
        wp.launch_tiled(coop_kernel, dim=[dim], inputs=list(inputs), block_dim=COOP_LANES, device=device)
    else:
        wp.launch(kernel, dim=dim, inputs=list(inputs), device=device)


class NeighborList:
    """Capped neighbour lists of `capacity` query points against one `UniformGrid`."""

    def __init__(self, capacity: int, max_neighbors: int, device=None, cooperative: bool = False,
                 lanes: int = 0):
        self.device = wp.get_device(device)
        self.cooperative = bool(cooperative)
        """Build with `build_neighbor_list_coop` (a block of COOP_LANES lanes per query point;
        the same lists) instead of one thread per query point."""
        self.lanes = int(lanes)
        """Build with `build_neighbor_list_laned`, this many threads of a warp per query point
        (LiquidParams.list_lanes, through lanes.device_lanes: 1 on the CPU; the same lists);
        0: `build_neighbor_list` (or the cooperative form) [count]."""
        self.capacity = int(max(1, capacity))
        self.max_neighbors = int(max_neighbors)
        """Cap per query point [count]."""
        self.count = wp.zeros(self.capacity, dtype=wp.int32, device=self.device)
        """Neighbours of each query point, int32[capacity]."""
        self.stride = self.capacity
        """Distance between consecutive neighbours of one query point in `list` [count]."""
        self.list = wp.zeros(self.capacity * self.max_neighbors, dtype=wp.int32, device=self.device)
        """Neighbour indices, int32[max_neighbors * capacity]: the k-th neighbour of query
        point i is list[k * stride + i] (column-major: a warp of threads i..i+31 reads one
        contiguous segment per k)."""
        self.overflow = wp.zeros(1, dtype=wp.int32, device=self.device)
        """Largest uncapped neighbour count seen when a row overflowed (0 = none), int32[1]."""
        self._no_points = wp.zeros(1, dtype=wp.vec4, device=self.device)
        """Stand-in for the packed points of a build given px / ph (never read)."""

    def build(self, qx, qh, qcount, grid: UniformGrid, px, ph, exclude_self: bool, pxh=None):
        """Fill the lists: query points (qx, qh, qcount) against the grid's points (px, ph).
        pxh: the same points packed as (x, h) in a vec4 array, read instead of px and ph
        (one load per candidate; the same lists). A grid built with its sorted points
        (`UniformGrid.sorted_points`, `points_fresh`) is read from those instead (no dependent
        load per candidate; the same lists)."""
        packed = 2 if grid.points_fresh else (1 if pxh is not None else 0)
        inputs = [qx, qh, qcount, grid.view, px, ph, pxh if packed == 1 else self._no_points, int(packed),
                  1 if exclude_self else 0, self.max_neighbors, self.stride, self.count, self.list, self.overflow]
        if self.lanes > 0 and not self.cooperative:
            L = self.lanes
            wp.launch(build_neighbor_list_laned, dim=laned_dim(self.capacity, L), device=self.device,
                      inputs=inputs[:-3] + [self.capacity, L] + inputs[-3:])
            return
        kernel = build_neighbor_list_fine if getattr(grid, "reach", 1) == 2 else build_neighbor_list
        launch_walk(kernel, build_neighbor_list_coop, self.capacity, inputs, self.cooperative, self.device)
