"""Uniform-grid neighbour search vs brute force (numpy) and vs wp.HashGrid."""

import os
from types import SimpleNamespace

import numpy as np
import pytest
import warp as wp

from wick.solver.neighbors import GridView, NeighborList, UniformGrid, grid_cell, grid_near

DEVICE = os.environ.get("WICK_TEST_DEVICE", "cpu")


def _brute(x, h, qx, qh, exclude_self):
    d2 = ((qx[:, None, :].astype(np.float64) - x[None, :, :]) ** 2).sum(-1)
    hij = 0.5 * (qh[:, None] + h[None, :])
    m = d2 < hij * hij
    if exclude_self:
        np.fill_diagonal(m, False)
    return [set(np.nonzero(row)[0].tolist()) for row in m]


def _lists(nl, n):
    cnt = nl.count.numpy()[:n]
    lst = nl.list.numpy().reshape(nl.max_neighbors, nl.stride).T  # column-major: [k * stride + i]
    return [set(lst[i, :cnt[i]].tolist()) for i in range(n)]


@pytest.mark.parametrize("cooperative", [False, True], ids=["thread", "coop"])
@pytest.mark.parametrize("seed", [0, 1])
def test_grid_matches_brute_force_mixed_radii(seed, cooperative):
    rng = np.random.default_rng(seed)
    cap = 700
    n_active = 523  # fewer than capacity: the count lives on the device
    x = rng.uniform(-0.3, 0.25, size=(cap, 3)).astype(np.float32)
    h = rng.uniform(0.04, 0.1, size=cap).astype(np.float32)  # mixed supports
    d = wp.get_device(DEVICE)
    xd = wp.array(x, dtype=wp.vec3, device=d)
    hd = wp.array(h, dtype=wp.float32, device=d)
    cnt = wp.array([n_active], dtype=wp.int32, device=d)
    # small table -> many hash collisions, which must not duplicate neighbours
    grid = UniformGrid(cap, cell_size=float(h.max()), device=d, table_size=64)
    grid.build(xd, cnt)
    nl = NeighborList(cap, 256, device=d, cooperative=cooperative)
    nl.build(xd, hd, cnt, grid, xd, hd, exclude_self=True)
    got = _lists(nl, n_active)
    ref = _brute(x[:n_active], h[:n_active], x[:n_active], h[:n_active], True)
    assert nl.overflow.numpy()[0] == 0
    assert got == ref
    # rows never contain duplicates
    cnt_np = nl.count.numpy()[:n_active]
    assert all(len(got[i]) == cnt_np[i] for i in range(n_active))
    # inactive points (index >= count) are never neighbours
    assert all(max(s, default=0) < n_active for s in got)


@pytest.mark.parametrize("cooperative", [False, True], ids=["thread", "coop"])
def test_packed_points_give_the_same_lists_in_the_same_order(cooperative):
    """NeighborList.build with the grid's points packed as (x, h) (`pxh`, what the liquid
    passes: FluidView.xh) gives exactly the lists of separate x and h arrays, order included,
    with overflowing rows (a cap below the densest row) and hash collisions."""
    rng = np.random.default_rng(7)
    cap, n_active = 900, 811
    x = rng.uniform(-0.2, 0.2, size=(cap, 3)).astype(np.float32)
    h = rng.uniform(0.05, 0.12, size=cap).astype(np.float32)
    d = wp.get_device(DEVICE)
    xd = wp.array(x, dtype=wp.vec3, device=d)
    hd = wp.array(h, dtype=wp.float32, device=d)
    xh = wp.array(np.column_stack([x, h]).astype(np.float32), dtype=wp.vec4, device=d)
    cnt = wp.array([n_active], dtype=wp.int32, device=d)
    grid = UniformGrid(cap, cell_size=float(h.max()), device=d, table_size=128)
    grid.build(xd, cnt)
    out = []
    for packed in (None, xh):
        nl = NeighborList(cap, 48, device=d, cooperative=cooperative)
        nl.build(xd, hd, cnt, grid, xd, hd, exclude_self=True, pxh=packed)
        out.append((nl.count.numpy().copy(), nl.list.numpy().copy(), int(nl.overflow.numpy()[0])))
    assert out[0][2] > 48  # some rows overflowed the cap
    assert np.array_equal(out[0][0], out[1][0]) and out[0][2] == out[1][2]
    lst0 = out[0][1].reshape(48, cap)
    lst1 = out[1][1].reshape(48, cap)
    for i in range(n_active):
        k = out[0][0][i]
        assert np.array_equal(lst0[:k, i], lst1[:k, i])


def test_grid_other_set_and_hashgrid():
    """Query points against a second point set (the boundary case) + wp.HashGrid agreement."""
    rng = np.random.default_rng(3)
    nq, npnt = 300, 900
    qx = rng.uniform(0.0, 0.5, size=(nq, 3)).astype(np.float32)
    px = rng.uniform(-0.1, 0.6, size=(npnt, 3)).astype(np.float32)
    hval = 0.1
    d = wp.get_device(DEVICE)
    qxd = wp.array(qx, dtype=wp.vec3, device=d)
    pxd = wp.array(px, dtype=wp.vec3, device=d)
    qhd = wp.full(nq, hval, dtype=wp.float32, device=d)
    phd = wp.full(npnt, hval, dtype=wp.float32, device=d)
    grid = UniformGrid(npnt, cell_size=hval, device=d)
    grid.build(pxd, wp.array([npnt], dtype=wp.int32, device=d))
    nl = NeighborList(nq, 128, device=d)
    nl.build(qxd, qhd, wp.array([nq], dtype=wp.int32, device=d), grid, pxd, phd, exclude_self=False)
    got = _lists(nl, nq)
    ref = _brute(px, np.full(npnt, hval), qx, np.full(nq, hval), False)
    assert got == ref

    # wp.HashGrid reference (its query returns candidates; filter by distance)
    hg = wp.HashGrid(32, 32, 32, device=d)
    hg.build(pxd, hval)

    @wp.kernel
    def hq(grid: wp.uint64, qx: wp.array(dtype=wp.vec3), px: wp.array(dtype=wp.vec3), r: float,
           out: wp.array2d(dtype=wp.int32), cnt: wp.array(dtype=wp.int32)):
        i = wp.tid()
        q = wp.hash_grid_query(grid, qx[i], r)
        n = int(0)
        for j in q:
            if wp.length(px[j] - qx[i]) < r:
                out[i, n] = j
                n += 1
        cnt[i] = n

    out = wp.zeros((nq, 128), dtype=wp.int32, device=d)
    hc = wp.zeros(nq, dtype=wp.int32, device=d)
    wp.launch(hq, dim=nq, inputs=[hg.id, qxd, pxd, hval], outputs=[out, hc], device=d)
    o, c = out.numpy(), hc.numpy()
    ref_hg = [set(o[i, :c[i]].tolist()) for i in range(nq)]
    assert got == ref_hg
    assert sum(len(s) for s in got) > 5 * nq  # the test is not vacuous


@pytest.mark.parametrize("counting", [True, False], ids=["counting", "radix"])
def test_sorted_candidates_give_the_same_lists_in_the_same_order(counting):
    """A grid that keeps each sorted slot's (x, h) (`UniformGrid(sorted_points=True)`, what
    liquid.sorted_candidates builds) holds exactly the points of its slots, and the lists read
    from it are those of the packed points, order, counts and overflow included: against the
    grid's own points (self excluded) and against another point set (the boundary's lists),
    with hash collisions and overflowing rows, after the counting sort and the radix sort."""
    rng = np.random.default_rng(11)
    cap, n_active = 900, 811
    x = rng.uniform(-0.2, 0.2, size=(cap, 3)).astype(np.float32)
    h = rng.uniform(0.05, 0.12, size=cap).astype(np.float32)
    qx = rng.uniform(-0.25, 0.25, size=(400, 3)).astype(np.float32)
    qh = rng.uniform(0.05, 0.12, size=400).astype(np.float32)
    d = wp.get_device(DEVICE)
    xd = wp.array(x, dtype=wp.vec3, device=d)
    hd = wp.array(h, dtype=wp.float32, device=d)
    xh = wp.array(np.column_stack([x, h]).astype(np.float32), dtype=wp.vec4, device=d)
    qxd = wp.array(qx, dtype=wp.vec3, device=d)
    qhd = wp.array(qh, dtype=wp.float32, device=d)
    cnt = wp.array([n_active], dtype=wp.int32, device=d)
    qcnt = wp.array([400], dtype=wp.int32, device=d)
    grid = UniformGrid(cap, cell_size=float(h.max()), device=d, table_size=128, counting=counting,
                       sorted_points=True)
    grid.build(xd, cnt, h=hd)
    assert grid.points_fresh
    # (one build for both: on a GPU the counting sort's order inside a bucket follows its atomics)
    plain = SimpleNamespace(view=grid.view, points_fresh=False)
    # the slots hold the points of their indices
    idx = grid.sorted_index.numpy()[:n_active]
    assert sorted(idx.tolist()) == list(range(n_active))
    np.testing.assert_array_equal(grid.sorted_xh.numpy()[:n_active], np.column_stack([x, h])[idx])
    for (qa, qb, qc, n, excl, width) in ((xd, hd, cnt, n_active, True, 48), (xd, hd, cnt, n_active, True, 256),
                                        (qxd, qhd, qcnt, 400, False, 32)):
        out = []
        for g, pxh in ((plain, xh), (grid, None)):
            nl = NeighborList(cap, width, device=d)
            nl.build(qa, qb, qc, g, xd, hd, exclude_self=excl, pxh=pxh)
            c = nl.count.numpy()[:n]
            lst = nl.list.numpy().reshape(width, nl.stride).T[:n]
            out.append((c.tolist(), [lst[i, :c[i]].tolist() for i in range(n)], int(nl.overflow.numpy()[0])))
        assert out[0] == out[1], (excl, width)
        assert sum(out[0][0]) > 5 * n  # not vacuous
        if width == 48:
            assert out[0][2] > 48  # rows overflowed the cap
        if excl:  # the query itself is never its own neighbour
            assert all(i not in row for i, row in enumerate(out[1][1]))


@pytest.mark.parametrize("counting", [True, False], ids=["counting", "radix"])
def test_cooperative_and_laned_lists_are_the_same_lists_in_the_same_order(counting):
    """build_neighbor_list_coop (a block of lanes per query point, a scan over the lanes) and
    build_neighbor_list_laned (lanes of a warp per query point, each over its own run of cells;
    one lane on the CPU, 2, 4 and 8 on a GPU), both walking the 27 cells one by one, write
    exactly what build_neighbor_list writes with its 9 row walks (one slot range per row inside
    a brick of grid_hash after the counting sort, three cells where a row crosses a brick or
    after the radix sort): the same neighbours in the same order, the same counts, the same
    overflow, also when rows overflow their cap."""
    rng = np.random.default_rng(7)
    cap, n = 900, 800
    x = rng.uniform(-0.05, 0.25, size=(cap, 3)).astype(np.float32)
    h = rng.uniform(0.05, 0.09, size=cap).astype(np.float32)
    d = wp.get_device(DEVICE)
    xd = wp.array(x, dtype=wp.vec3, device=d)
    hd = wp.array(h, dtype=wp.float32, device=d)
    cnt = wp.array([n], dtype=wp.int32, device=d)
    grid = UniformGrid(cap, cell_size=float(h.max()), device=d, table_size=256, counting=counting)
    grid.build(xd, cnt)
    assert grid.view.rows == (1 if counting else 0)
    cells = np.floor(x[:n] / float(h.max())).astype(int)
    assert {0, 7} & set((cells[:, 0] & 7).tolist()) and {1, 2} <= set((cells[:, 0] & 7).tolist())  # both row paths
    out = []
    forms = [(False, 0), (True, 0)] + [(False, L) for L in ((1, 2, 4, 8) if d.is_cuda else (1,))]
    for coop, lanes in forms:
        for width in (256, 24):  # 24: many rows overflow
            nl = NeighborList(cap, width, device=d, cooperative=coop, lanes=lanes)
            nl.build(xd, hd, cnt, grid, xd, hd, exclude_self=True)
            c = nl.count.numpy()[:n]
            lst = nl.list.numpy().reshape(width, nl.stride).T[:n]
            rows = [lst[i, :c[i]].tolist() for i in range(n)]
            out.append((c.tolist(), rows, int(nl.overflow.numpy()[0])))
    for k in range(1, len(forms)):
        assert out[2 * k] == out[0] and out[2 * k + 1] == out[1], forms[k]
    assert out[1][2] > 24 and out[0][2] == 0  # the narrow lists overflowed, the wide ones did not
    assert min(out[0][0]) > 0 and sum(out[0][0]) > 20 * n  # not vacuous


@wp.kernel
def _near_of(q: wp.array(dtype=wp.vec3), grid: GridView, out: wp.array(dtype=wp.int32)):
    i = wp.tid()
    out[i] = wp.where(grid_near(grid, grid_cell(q[i], grid.inv_cell_size)), 1, 0)


def test_dilated_grid_near_flags_never_miss_a_point_and_skip_far_queries():
    """UniformGrid(dilate=True): grid_near(c) is true wherever a point lies in one of the 27
    cells around c (brute force over the cells, so a walk it skips would have found nothing),
    and false for most queries far from every point (a sheet of points, queries in a box)."""
    rng = np.random.default_rng(5)
    cs = 0.05
    n = 3000
    pts = np.column_stack([rng.uniform(0, 1, n), 0.5 + rng.uniform(-0.01, 0.01, n), rng.uniform(0, 1, n)])
    q = rng.uniform(-0.1, 1.1, size=(20000, 3))
    d = wp.get_device(DEVICE)
    px = wp.array(pts.astype(np.float32), dtype=wp.vec3, device=d)
    grid = UniformGrid(n, cell_size=cs, device=d, dilate=True)
    grid.build(px, wp.array([n], dtype=wp.int32, device=d))
    qd = wp.array(q.astype(np.float32), dtype=wp.vec3, device=d)
    out = wp.zeros(len(q), dtype=wp.int32, device=d)
    wp.launch(_near_of, dim=len(q), inputs=[qd, grid.view], outputs=[out], device=d)
    near = out.numpy().astype(bool)
    pc = np.floor(pts.astype(np.float32) * np.float32(1.0 / cs)).astype(np.int64)
    qc = np.floor(q.astype(np.float32) * np.float32(1.0 / cs)).astype(np.int64)
    occupied = {tuple(c) for c in pc}
    truth = np.array([any((c[0] + dx, c[1] + dy, c[2] + dz) in occupied
                          for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)) for c in qc])
    assert truth.sum() > 500  # some queries are near the sheet
    assert not np.any(truth & ~near)  # never a miss
    # most far queries are skipped: the rest share a bucket with a near cell (here ~1,300
    # marked cells in 8,192 buckets, so ~16 % of the far queries still walk)
    assert (~near).sum() > 0.7 * (~truth).sum()
    # without dilate every bucket may be near
    plain = UniformGrid(n, cell_size=cs, device=d)
    plain.build(px, wp.array([n], dtype=wp.int32, device=d))
    wp.launch(_near_of, dim=len(q), inputs=[qd, plain.view], outputs=[out], device=d)
    assert out.numpy().all()


def test_dilated_grid_gives_the_same_lists_and_empty_lists_far_away():
    """build_neighbor_list against a dilated grid (UniformGrid(dilate=True), what
    liquid.boundary_near_flags builds for the boundary) skips a query with no point in its 27
    cells: the same lists in the same order as against the plain grid (on the CPU; on a GPU
    the same neighbours, since two grids built there order their buckets anew), the far
    queries' lists empty (a sheet of points and queries above and far above it)."""
    rng = np.random.default_rng(13)
    g = np.arange(-0.3, 0.3, 0.01)
    X, Z = np.meshgrid(g, g)
    pts = np.stack([X.ravel(), np.zeros(X.size), Z.ravel()], 1).astype(np.float32)
    n = len(pts)
    h = np.full(n, 0.03, np.float32)
    q = np.concatenate([rng.uniform([-0.3, -0.02, -0.3], [0.3, 0.02, 0.3], (600, 3)),
                        rng.uniform([-0.3, 0.1, -0.3], [0.3, 0.5, 0.3], (600, 3))]).astype(np.float32)
    qh = np.full(len(q), 0.03, np.float32)
    d = wp.get_device(DEVICE)
    xd = wp.array(pts, dtype=wp.vec3, device=d)
    hd = wp.array(h, dtype=wp.float32, device=d)
    qd = wp.array(q, dtype=wp.vec3, device=d)
    qhd = wp.array(qh, dtype=wp.float32, device=d)
    cnt = wp.array([n], dtype=wp.int32, device=d)
    qc = wp.array([len(q)], dtype=wp.int32, device=d)
    out = []
    for dilate in (False, True):
        grid = UniformGrid(n, 0.03, device=d, dilate=dilate, sorted_points=True)
        grid.build(xd, cnt, h=hd)
        nl = NeighborList(len(q), 64, device=d)
        nl.count.fill_(-1)  # (every count is written, the far ones too)
        nl.build(qd, qhd, qc, grid, xd, hd, exclude_self=False)
        c = nl.count.numpy()
        lst = nl.list.numpy().reshape(64, nl.stride).T
        out.append((c.tolist(), [lst[i, :c[i]].tolist() for i in range(len(q))]))
    if not d.is_cuda:
        assert out[0] == out[1]
    else:  # (two grids built on a GPU: the counting sort's atomics order each bucket anew)
        assert out[0][0] == out[1][0] and [sorted(r) for r in out[0][1]] == [sorted(r) for r in out[1][1]]
    c = np.array(out[1][0])
    assert (c[:600] > 0).mean() > 0.9 and (c[600:] == 0).all()
    assert [set(r) for r in out[1][1]] == _brute(pts, h, q, qh, False)


@pytest.mark.parametrize("counting", [True, False], ids=["counting", "radix"])
def test_fine_cells_give_the_brute_force_neighbours_in_every_form(counting):
    """UniformGrid(reach=2) (liquid.fine_cells): cells of half the largest support, a query
    walks the 125 cells around its own. build_neighbor_list_fine (25 rows of 5 after the
    counting sort: one slot range where the row lies inside a brick of 8, two where it
    crosses one; cell by cell after the radix sort), the cooperative and the laned builds find
    exactly the brute-force neighbours of mixed supports, in the same order as one another
    (the finer cells', x fastest), also with a small table (colliding buckets), the sorted
    points and narrow rows that overflow. And they hold fewer candidates than the 27 cells of
    the support: the point of the switch."""
    rng = np.random.default_rng(21)
    cap, n = 900, 800
    x = rng.uniform(-0.12, 0.2, size=(cap, 3)).astype(np.float32)
    h = rng.uniform(0.05, 0.09, size=cap).astype(np.float32)
    hmax = float(h.max())
    d = wp.get_device(DEVICE)
    xd = wp.array(x, dtype=wp.vec3, device=d)
    hd = wp.array(h, dtype=wp.float32, device=d)
    cnt = wp.array([n], dtype=wp.int32, device=d)
    ref = _brute(x[:n], h[:n], x[:n], h[:n], True)
    cells = np.floor(x[:n] / np.float32(0.5 * hmax)).astype(int)
    lx = set((cells[:, 0] & 7).tolist())
    assert {0, 1, 6, 7} & lx and {2, 3, 4, 5} & lx  # rows across a brick's edge and inside one
    for table, points in ((256, False), (4096, True)):
        grid = UniformGrid(cap, cell_size=0.5 * hmax, device=d, table_size=table, counting=counting,
                           sorted_points=points, reach=2)
        grid.build(xd, cnt, h=hd)
        assert grid.view.reach == 2 and grid.view.rows == (1 if counting else 0)
        out = []
        forms = [(False, 0), (True, 0)] + [(False, L) for L in ((1, 2, 4, 8) if d.is_cuda else (1,))]
        for coop, lanes in forms:
            for width in (256, 24):
                nl = NeighborList(cap, width, device=d, cooperative=coop, lanes=lanes)
                nl.build(xd, hd, cnt, grid, xd, hd, exclude_self=True)
                c = nl.count.numpy()[:n]
                lst = nl.list.numpy().reshape(width, nl.stride).T[:n]
                out.append((c.tolist(), [lst[i, :c[i]].tolist() for i in range(n)], int(nl.overflow.numpy()[0])))
        assert [set(r) for r in out[0][1]] == ref
        assert out[0][2] == 0 and out[1][2] > 24
        for k in range(1, len(forms)):
            assert out[2 * k] == out[0] and out[2 * k + 1] == out[1], (table, forms[k])
    # the candidates: points in the walked cells, 125 of h / 2 against 27 of h
    def candidates(cs, r):
        c = np.floor(x[:n] / np.float32(cs)).astype(int)
        return np.mean([(np.abs(c - c[i]).max(1) <= r).sum() for i in range(n)])
    assert candidates(0.5 * hmax, 2) < 0.75 * candidates(hmax, 1)


def test_fine_cells_near_flags_and_boundary_volumes():
    """A dilated grid of reach 2 flags the buckets within two cells of a point (never a miss
    against brute force over the 125 cells), and the Akinci volumes over it are those over
    the grid of the support (the same sums in another order: float rounding)."""
    from wick.solver.sph.boundary_akinci2012 import compute_boundary_volume
    rng = np.random.default_rng(3)
    cs = 0.02
    n = 2500
    pts = np.column_stack([rng.uniform(0, 0.6, n), 0.3 + rng.uniform(-0.005, 0.005, n),
                           rng.uniform(0, 0.6, n)]).astype(np.float32)
    d = wp.get_device(DEVICE)
    px = wp.array(pts, dtype=wp.vec3, device=d)
    cnt = wp.array([n], dtype=wp.int32, device=d)
    grid = UniformGrid(n, cell_size=cs, device=d, dilate=True, reach=2, table_size=1 << 16)  # (~15k marked cells)
    grid.build(px, cnt)
    q = rng.uniform(-0.1, 0.7, size=(20000, 3)).astype(np.float32)
    qd = wp.array(q, dtype=wp.vec3, device=d)
    out = wp.zeros(len(q), dtype=wp.int32, device=d)
    wp.launch(_near_of, dim=len(q), inputs=[qd, grid.view], outputs=[out], device=d)
    near = out.numpy().astype(bool)
    occupied = {tuple(c) for c in np.floor(pts * np.float32(1.0 / cs)).astype(np.int64)}
    qc = np.floor(q * np.float32(1.0 / cs)).astype(np.int64)
    r = range(-2, 3)
    truth = np.array([any((c[0] + a, c[1] + b, c[2] + e) in occupied for a in r for b in r for e in r) for c in qc])
    assert truth.sum() > 1000 and not np.any(truth & ~near)
    assert (~near).sum() > 0.5 * (~truth).sum()
    # Akinci volumes: support 2 cs, over the grid of cell 2 cs (reach 1) and of cs (reach 2)
    hb = 2 * cs
    vols = []
    for cell, reach in ((hb, 1), (cs, 2)):
        g = UniformGrid(n, cell_size=cell, device=d, reach=reach)
        g.build(px, cnt)
        v = wp.zeros(n, dtype=wp.float32, device=d)
        wp.launch(compute_boundary_volume, dim=n, inputs=[px, n, g.view, hb, 1.0, n], outputs=[v], device=d)
        vols.append(v.numpy())
    assert vols[0].min() > 0
    np.testing.assert_allclose(vols[1], vols[0], rtol=2e-6)
