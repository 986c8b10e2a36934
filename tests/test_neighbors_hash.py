"""The hash grid's bucket function spreads the cells of a flat sheet and of a liquid block
(issue 7): few distinct cells share a bucket, so a grid walk visits little more than the
points of its 27 cells. Exact reference: numpy brute force over the same cells."""

from __future__ import annotations

import numpy as np
import warp as wp

from wick.solver.neighbors import grid_hash

DEVICE = "cpu"


@wp.kernel
def _hash_cells(cells: wp.array(dtype=wp.vec3i), mask: int, out: wp.array(dtype=wp.int32)):
    i = wp.tid()
    out[i] = grid_hash(cells[i], mask)


def _buckets(cells: np.ndarray, table: int) -> np.ndarray:
    c = wp.array(cells.astype(np.int32), dtype=wp.vec3i, device=DEVICE)
    out = wp.zeros(len(cells), dtype=wp.int32, device=DEVICE)
    wp.launch(_hash_cells, dim=len(cells), inputs=[c, table - 1], outputs=[out], device=DEVICE)
    return out.numpy()


def _walk_ratio(points: np.ndarray, queries: np.ndarray, cell: float, table: int) -> float:
    """Points visited by the 27-bucket walks of the queries / points in their 27 cells."""
    pc = np.floor(points / cell).astype(np.int64)
    cells, inv = np.unique(pc, axis=0, return_inverse=True)
    per_cell = np.bincount(inv.ravel(), minlength=len(cells))
    per_bucket = np.bincount(_buckets(cells, table), weights=per_cell, minlength=table)
    lookup = {tuple(c): n for c, n in zip(cells, per_cell)}
    qc = np.floor(queries / cell).astype(np.int64)
    offs = np.array([(dx, dy, dz) for dz in (-1, 0, 1) for dy in (-1, 0, 1) for dx in (-1, 0, 1)])
    walk = qc[:, None, :] + offs[None, :, :]
    visited = per_bucket[_buckets(walk.reshape(-1, 3), table)].sum()
    ideal = sum(lookup.get(tuple(c), 0) for c in walk.reshape(-1, 3))
    return float(visited) / float(ideal)


def test_flat_sheet_cells_take_distinct_buckets_and_walks_stay_close_to_ideal():
    cell = 0.0206  # fig1_full's coupler cell: the largest liquid-pore pair support
    g = np.arange(-0.6, 0.6, 0.00707)
    X, Z = np.meshgrid(g, g)
    pores = np.stack([X.ravel(), np.full(X.size, 0.6), Z.ravel()], 1)  # a 1.2 m sheet at y = 0.6
    cells = np.unique(np.floor(pores / cell).astype(np.int64), axis=0)
    table = 65536  # UniformGrid's table for 28,900 points
    n_buckets = len(np.unique(_buckets(cells, table)))
    # a uniform random hash fills table (1 - exp(-n / table)) buckets: 3,390 of 65,536 for 3,481 cells
    expected = table * (1.0 - np.exp(-len(cells) / table))
    assert n_buckets >= 0.98 * expected, (n_buckets, expected)  # the XOR hash gave 2,479
    rng = np.random.default_rng(0)
    q = np.stack([rng.uniform(-0.5, 0.5, 1500), 0.6 + rng.uniform(-0.02, 0.02, 1500), rng.uniform(-0.5, 0.5, 1500)], 1)
    assert _walk_ratio(pores, q, cell, table) < 1.2  # the XOR hash: 1.77


def test_liquid_block_walks_stay_close_to_ideal():
    n = 30
    a = np.arange(n) * 0.01
    block = np.stack(np.meshgrid(a, a, a), -1).reshape(-1, 3) + np.array([-0.15, 0.6, -0.15])
    rng = np.random.default_rng(1)
    q = block[rng.choice(len(block), 800)]
    assert _walk_ratio(block, q, 0.0206, 1 << 17) < 1.1  # the XOR hash: 1.3


def test_bucket_is_murmur3_fmix32_of_the_summed_primes_of_the_brick():
    """Exact reference: the bucket of a cell, negative coordinates included, is MurmurHash3's
    fmix32 of bx p1 + y p2 + z p3 (mod 2^32) for its brick bx = floor(x / 8), times 8, plus
    x mod 8, masked (Python integers). So a row of three cells inside a brick takes three
    consecutive buckets (the row walks of the neighbour lists)."""
    rng = np.random.default_rng(2)
    cells = rng.integers(-2000, 2000, size=(200, 3))
    mask = (1 << 20) - 1

    def ref(x, y, z):
        m = 0xFFFFFFFF
        h = ((x >> 3) * 73856093 + y * 19349663 + z * 83492791) & m
        h ^= h >> 16
        h = (h * 0x85EBCA6B) & m
        h ^= h >> 13
        h = (h * 0xC2B2AE35) & m
        h ^= h >> 16
        return ((h << 3) | (x & 7)) & mask

    got = _buckets(cells, mask + 1)
    assert list(got) == [ref(*map(int, c)) for c in cells]
    row = np.array([[8 * 5 + k, -3, 7] for k in range(8)])  # one brick: consecutive buckets
    b = _buckets(row, mask + 1)
    assert list(np.diff(b)) == [1] * 7 and b[0] % 8 == 0


def test_counting_sort_grid_is_the_radix_sort_grid_bit_for_bit_on_the_cpu():
    """UniformGrid's counting sort (the default without shot.deterministic) against its radix
    sort: on the CPU the atomics run in thread order, so every bucket holds the same points in
    the same (index) order; inactive points (index >= count) are in no bucket. Checked on a
    clustered cloud whose buckets hold up to dozens of points, with a third of the capacity off."""
    from wick.solver.neighbors import UniformGrid

    rng = np.random.default_rng(3)
    cap = 6000
    x = np.concatenate([rng.normal(0.0, 0.05, (cap // 2, 3)), rng.uniform(-0.5, 0.5, (cap - cap // 2, 3))])
    xa = wp.array(x.astype(np.float32), dtype=wp.vec3, device=DEVICE)
    count = wp.array([4000], dtype=wp.int32, device=DEVICE)
    assert UniformGrid(8, 0.03, DEVICE).counting  # (the default without shot.deterministic)
    grids = [UniformGrid(cap, 0.03, DEVICE, counting=c) for c in (False, True)]
    for g in grids:
        g.build(xa, count)
    radix, counting = grids
    assert counting.counting and not radix.counting
    start, end = radix.cell_start.numpy(), radix.cell_end.numpy()
    np.testing.assert_array_equal(counting.cell_end.numpy() - counting.cell_start.numpy(), end - start)
    occupied = np.nonzero(end > start)[0]
    assert (end - start).max() > 20 and (end - start).sum() == 4000
    si_r, si_c = radix.sorted_index.numpy(), counting.sorted_index.numpy()
    cs_c = counting.cell_start.numpy()
    for b in occupied:
        np.testing.assert_array_equal(si_c[cs_c[b]:cs_c[b] + end[b] - start[b]], si_r[start[b]:end[b]])
    listed = np.concatenate([si_c[cs_c[b]:cs_c[b] + end[b] - start[b]] for b in occupied])
    assert listed.max() < 4000 and len(np.unique(listed)) == 4000
