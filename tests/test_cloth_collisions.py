"""Cloth collisions (Bridson, Fedkiw & Anderson 2002): sphere drape, 20 m/s throw at a thin
box, self-folding with no edge-triangle intersection."""

import numpy as np
import warp as wp
import pytest

from wick.io.sampling import triangulate_collider
from wick.solver.cloth.solver import ClothSolver
from wick.solver.spec import ColliderSpec, ClothSpec, SceneSpec

from cloth_helpers import convex_inside, edge_triangle_intersections, grid


def _mesh_collider(**kw):
    c = ColliderSpec(**kw)
    c.vertices, c.triangles = triangulate_collider(c, 0.01)
    return c


def test_cloth_dropped_on_sphere_never_has_a_vertex_inside(device):
    R = 0.25
    ball = _mesh_collider(name="ball", kind="sphere", center=(0.0, 0.0, 0.0), radius=R)
    v, t = grid(15, 0.8, origin=(-0.4, -0.4), y=0.3)
    sc = SceneSpec(cloths=[ClothSpec("c", v, t)], colliders=[ball])
    s = ClothSolver(sc, device)
    dt = sc.frame_dt / sc.substeps
    worst = 0
    for _ in range(24 * sc.substeps):  # 1 s
        s.step(dt)
        x = s.x.numpy()
        worst = max(worst, int(convex_inside(x, ball.vertices, ball.triangles).sum()))
    assert worst == 0
    # it drapes: the centre rests on top of the ball (thickness 2 mm), the rim hangs below the equator
    centre = x[len(x) // 2]
    assert centre[1] == pytest.approx(R, abs=0.01)
    assert x[:, 1].min() < -0.1
    assert edge_triangle_intersections(x, s.edges, t) == 0


def _intersection_free(x, s):
    """No crossing edge-triangle pair in the solver's mesh at positions x (float64 brute force)."""
    tri = s.tri_indices.numpy().reshape(-1, 3)
    return edge_triangle_intersections(x, s.edges, tri) == 0


GPU_DIVERGES = ("on a GPU float atomics add in another order each run and a folding sheet is chaotic: two runs "
                "of one build end centimetres apart (measured on an H200, tenth session), so only each run's own "
                "guarantees are checked there")


def _segment_hits_box(p, q, lo, hi):
    """Per row: does the segment p -> q enter the open box (lo, hi)? (slab test)"""
    d = q - p
    t0 = np.zeros(len(p))
    t1 = np.ones(len(p))
    for k in range(3):
        dk = d[:, k]
        with np.errstate(divide="ignore", invalid="ignore"):
            a = (lo[k] - p[:, k]) / dk
            b = (hi[k] - p[:, k]) / dk
        par = np.abs(dk) < 1e-15
        inside = (p[:, k] > lo[k]) & (p[:, k] < hi[k])
        a = np.where(par, np.where(inside, -np.inf, np.inf), a)
        b = np.where(par, np.inf, b)  # parallel: the whole segment inside the slab, or never
        t0 = np.maximum(t0, np.minimum(a, b))
        t1 = np.minimum(t1, np.maximum(a, b))
    return t0 < t1


def test_cloth_thrown_at_20_m_per_s_never_passes_through_a_thin_box(device):
    half = np.array([0.1, 0.005, 0.1])  # a 1 cm thick board, smaller than the cloth
    board = _mesh_collider(name="board", kind="box", center=(0.0, 0.0, 0.0), half_extents=tuple(half))
    v, t = grid(14, 0.4, origin=(-0.2, -0.2), y=0.25)
    sc = SceneSpec(cloths=[ClothSpec("c", v, t, initial_velocity=(0.0, -20.0, 0.0))], colliders=[board])
    s = ClothSolver(sc, device)
    dt = sc.frame_dt / sc.substeps
    assert 20.0 * dt > 10 * 2 * half[1]  # one substep moves ten board thicknesses
    lo, hi = -half + 1e-6, half - 1e-6
    crossings = 0
    x_prev = s.x.numpy().copy()
    for _ in range(12 * sc.substeps):  # 0.5 s
        s.step(dt)
        x = s.x.numpy().copy()
        crossings += int(_segment_hits_box(x_prev.astype(np.float64), x.astype(np.float64), lo, hi).sum())
        x_prev = x
    assert crossings == 0
    # the cloth was stopped by the board: its middle (rest |x|, |z| < 5 cm) sits on the top face
    mid = (np.abs(v[:, 0]) < 0.05) & (np.abs(v[:, 2]) < 0.05)
    assert mid.sum() >= 9 and np.all(x[mid, 1] > half[1]) and np.all(x[mid, 1] < 0.06)
    assert (x[mid, 1] < half[1] + 0.005).sum() >= 4  # in contact (thickness 2 mm); the rest folded on top
    # and the rest wrapped around it
    assert x[:, 1].min() < -0.05


def test_cloth_folding_onto_itself_never_self_intersects(device):
    n = 12
    g, t = grid(n, 0.4)
    # a vertical, slightly wavy sheet standing on its lower edge 1 cm above the ground: it buckles
    v = np.stack([g[:, 0] - 0.2, g[:, 2] + 0.01, 0.03 * np.sin(7.0 * g[:, 2])], 1).astype(np.float32)
    ground = _mesh_collider(name="ground", kind="plane", center=(0.0, 0.0, 0.0), normal=(0.0, 1.0, 0.0), size=2.0)
    sc = SceneSpec(cloths=[ClothSpec("c", v, t)], colliders=[ground])
    s = ClothSolver(sc, device)
    dt = sc.frame_dt / sc.substeps
    counts = []
    for _ in range(24):  # 1 s
        for _ in range(sc.substeps):
            s.step(dt)
        counts.append(edge_triangle_intersections(s.x.numpy(), s.edges, t))
    x = s.x.numpy()
    assert counts == [0] * 24
    # it did fold: the 40 cm sheet lies in a pile a few cm high, so layers overlap
    assert x[:, 1].max() < 0.1
    assert s.collisions.stats()["ccd_hits"] > 0
    assert x[:, 1].min() >= 0.0019  # and stays on top of the ground (thickness 2 mm)


def _strip(nx, nz, length, width, y):
    """nx x nz vertex strip along x, centred on x = z = 0, at height y (alternating diagonals)."""
    xs = np.linspace(-0.5 * length, 0.5 * length, nx)
    zs = np.linspace(-0.5 * width, 0.5 * width, nz)
    X, Z = np.meshgrid(xs, zs, indexing="ij")
    v = np.stack([X.ravel(), np.full(X.size, y), Z.ravel()], 1).astype(np.float32)
    t = []
    for i in range(nx - 1):
        for j in range(nz - 1):
            a = i * nz + j
            b, c, d = a + 1, a + nz, a + nz + 1
            t += [(a, b, d), (a, d, c)] if (i + j) % 2 == 0 else [(a, b, c), (b, d, c)]
    return v, np.asarray(t, np.int32)


def _segment_triangle_crossings(x, edges, verts, tris):
    """(edge, triangle) pairs where the cloth segment crosses the collider triangle (float64)."""
    e = np.asarray(edges)
    x = np.asarray(x, np.float64)
    w = np.asarray(verts, np.float64)
    p, q = x[e[:, 0]][:, None], x[e[:, 1]][:, None]
    a, b, c = w[tris[:, 0]][None], w[tris[:, 1]][None], w[tris[:, 2]][None]
    n = np.cross(b - a, c - a)
    dp = ((p - a) * n).sum(-1)
    dq = ((q - a) * n).sum(-1)
    cand = dp * dq < 0
    tt = dp / np.where(cand, dp - dq, 1.0)
    r = p + tt[..., None] * (q - p)
    s1 = (np.cross(b - a, r - a) * n).sum(-1)
    s2 = (np.cross(c - b, r - b) * n).sum(-1)
    s3 = (np.cross(a - c, r - c) * n).sum(-1)
    inside = ((s1 > 0) & (s2 > 0) & (s3 > 0)) | ((s1 < 0) & (s2 < 0) & (s3 < 0))
    return int((cand & inside).sum())


@pytest.mark.parametrize("edge_edge", [True, False])
def test_strip_dropped_across_a_thin_bar_hangs_over_its_edges(device, monkeypatch, edge_edge):
    """A coarse 12 x 2 strip (5 cm between vertices) falls across a 6 mm bar lying between two
    of its vertex columns, so no cloth vertex ever meets the bar: only the cloth-edge vs
    collider-edge test (COLLIDER_EDGE_EDGE) holds it; without it the bar cuts through."""
    import wick.solver.cloth.collisions_bridson2002 as bridson

    monkeypatch.setattr(bridson, "COLLIDER_EDGE_EDGE", edge_edge)
    half = np.array([0.003, 0.003, 0.15])  # along z, longer than the strip is wide
    bar = _mesh_collider(name="bar", kind="box", center=(0.0, 0.0, 0.0), half_extents=tuple(half))
    v, t = _strip(12, 2, 0.55, 0.1, y=0.03)  # columns at x = +-0.025, +-0.075, ...: none over the bar
    assert np.abs(v[:, 0]).min() > 5 * half[0]
    sc = SceneSpec(cloths=[ClothSpec("c", v, t)], colliders=[bar])
    s = ClothSolver(sc, device)
    dt = sc.frame_dt / sc.substeps
    bv, bt = bar.vertices, np.asarray(bar.triangles).reshape(-1, 3)
    crossings = 0
    for _ in range(8 * sc.substeps):  # 1/3 s
        s.step(dt)
        crossings += _segment_triangle_crossings(s.x.numpy(), s.edges, bv, bt)
    x = s.x.numpy()
    mid = np.abs(v[:, 0]) < 0.03  # the two columns next to the bar
    if not edge_edge:
        assert crossings > 0  # the bar passed between the vertices
        assert x[mid, 1].max() < -half[1]  # and the strip fell past it
        return
    assert crossings == 0
    assert s.collisions.stats()["collider_edge_hits"] > 0
    # it hangs over the bar: the middle edges rest on its top edges (thickness 2 mm), the ends droop
    assert np.all(x[mid, 1] > half[1] - 0.004) and np.all(x[mid, 1] < half[1] + 0.01)
    assert x[:, 1].min() < -0.1


def test_ccd_distance_cull_never_drops_a_hit(device):
    """The cull before vf_ccd / ee_ccd (start distance minus max_disp_rel, the most the
    distance can shrink, above (1 + CCD_CULL_MARGIN) eta) only skips pairs the exact test
    rejects: 20,000 random moving vertex-triangle and edge-edge pairs, many of them close
    or crossing, through both the cull and the full cubic test."""
    import warp as wp

    import wick.solver.cloth.collisions_bridson2002 as br

    @wp.kernel
    def probe(pts: wp.array2d(dtype=wp.vec3), eta: float, culled: wp.array2d(dtype=wp.int32),
              hit: wp.array2d(dtype=wp.int32)):
        k = wp.tid()
        p0, p1, a0, a1 = pts[k, 0], pts[k, 1], pts[k, 2], pts[k, 3]
        b0, b1, c0, c1 = pts[k, 4], pts[k, 5], pts[k, 6], pts[k, 7]
        # vertex p vs triangle abc
        w = br.closest_point_triangle(p0, a0, b0, c0)
        d = wp.length(p0 - (w[0] * a0 + w[1] * b0 + w[2] * c0))
        culled[k, 0] = wp.where(d - br.max_disp_rel(a1 - a0, p1 - p0, b1 - b0, c1 - c0)
                                > (1.0 + br.CCD_CULL_MARGIN) * eta, 1, 0)
        hit[k, 0] = wp.where(br.vf_ccd(p0, p1, a0, a1, b0, b1, c0, c1, eta) >= 0.0, 1, 0)
        # edge pa vs edge bc
        uv = br.closest_segments(p0, a0, b0, c0)
        d2 = wp.length((p0 + uv[0] * (a0 - p0)) - (b0 + uv[1] * (c0 - b0)))
        culled[k, 1] = wp.where(d2 - br.max_disp_rel(p1 - p0, a1 - a0, b1 - b0, c1 - c0)
                                > (1.0 + br.CCD_CULL_MARGIN) * eta, 1, 0)
        hit[k, 1] = wp.where(br.ee_ccd(p0, p1, a0, a1, b0, b1, c0, c1, eta) >= 0.0, 1, 0)

    rng = np.random.default_rng(7)
    n = 20000
    x0 = rng.uniform(-0.01, 0.01, (n, 4, 3))
    # motions from tiny to larger than the primitives, so hits, near misses and far pairs mix
    scale = 10.0 ** rng.uniform(-4.0, -1.8, (n, 1, 1))
    x1 = x0 + rng.normal(0.0, 1.0, (n, 4, 3)) * scale
    pts = np.stack([x0, x1], 2).reshape(n, 8, 3).astype(np.float32)
    eta = 4e-4
    culled = wp.zeros((n, 2), dtype=wp.int32, device=device)
    hit = wp.zeros((n, 2), dtype=wp.int32, device=device)
    wp.launch(probe, dim=n, inputs=[wp.array(pts, dtype=wp.vec3, device=device), eta], outputs=[culled, hit],
              device=device)
    culled, hit = culled.numpy(), hit.numpy()
    assert ((culled == 1) & (hit == 1)).sum() == 0
    assert hit.sum(0).min() > 200  # hits were there to drop ...
    assert culled.mean(0).min() > 0.3  # ... and the cull does skip work


def _run_passes(s, dt, substeps=90, each=None):
    """Step cloth solver s for `substeps` substeps of dt [s] (calling each(k) after substep k):
    its end positions, the (collision iterations, fail-safe passes) statistics of every substep
    (BridsonCollisions.pass_stats), and the collision counters (BridsonCollisions.stats)."""
    passes = []
    for k in range(substeps):
        s.step(dt)
        if each is not None:
            each(k)
        passes.append(s.collisions.pass_stats())
    return s.x.numpy(), passes, s.collisions.stats()


def _passes_seen(passes):
    """(collision iterations, fail-safe passes) per substep, a fail-safe that did not run
    counted as the one pass that finds nothing: with collision.static_test_in_iterations the
    fail-safe runs only where a node is dirty at its start, and otherwise its first pass would
    have found nothing (BridsonCollisions.failsafe_gated)."""
    return [(p["collision_iterations"], max(p["failsafe_passes"], 1)) for p in passes]


def test_unpadded_boxes_and_the_cull_change_no_result(device):
    """The triangle BVHs without the padding (collisions: the thickness; wet bonds: thickness
    + release distance), and the CCD distance cull, give the folding wet sheet (contacts, CCD
    hits, fail-safe reverts, wet bonds) exactly the old result: the same positions after 60
    substeps on the CPU, the same hit and revert counts."""
    import wick.solver.cloth.collisions_bridson2002 as br
    from test_cloth_nosync import _buckling_sheet

    out = []
    for old in (True, False):
        s, _, dt = _buckling_sheet(device)
        if old:  # as before issue 7's cull: boxes grown by the thickness, every pair through the cubic
            s.collisions.pad = float(s.collisions.thickness.numpy().max())
            s.collisions.ccd_cull = 1.0e30
            s.adhesion.pad = s.collisions.pad + float(s.scene.adhesion.release_distance)  # the wet bonds' search
        assert (s.collisions.pad > 0) == old and s.collisions.ccd_cull == (1.0e30 if old else 1.0 + br.CCD_CULL_MARGIN)
        for _ in range(60):
            s.step(dt)
        st = s.collisions.stats()
        out.append((s.x.numpy(), st["ccd_hits"], st["failsafe_reverts"], s.stats()["adhesion_passes"] > 0))
    assert out[0][1] > 0 and out[0][2] > 0 and out[0][3]
    if device == "cpu":
        assert out[0][1:] == out[1][1:]
        assert np.array_equal(out[0][0], out[1][0])
    else:  # (GPU_DIVERGES)
        assert all(_intersection_free(o[0], s) for o in out)


def test_incremental_passes_give_exactly_the_full_result(device):
    """CollisionParams.incremental: after a substep's first contact pass only the pairs with a
    dirty node are tested (BridsonCollisions.dirty). The folding wet sheet (self contacts, CCD hits,
    fail-safe reverts, wet bonds, the ground) ends exactly where testing every pair in every
    pass puts it, with the same passes and reverts, while most of the later passes' nodes are
    clean."""
    from test_cloth_nosync import _buckling_sheet

    out = []
    clean = []
    for inc in (False, True):
        s, _, dt = _buckling_sheet(device, incremental=inc)
        assert s.collisions.incremental == inc
        def note_clean(k):
            if inc and k >= 30:
                clean.append(1.0 - float(s.collisions.dirty.numpy().mean()))

        x, passes, st = _run_passes(s, dt, each=note_clean)
        out.append((x, st["failsafe_reverts"], st["failsafe_full_reverts"], _passes_seen(passes), st["ccd_hits"]))
    full, inc = out
    assert full[1] > 0 and full[4] > 0  # reverts and hits happened
    assert max(p[0] for p in full[3]) > 1  # later iterations ran
    if device == "cpu":  # (on a GPU float atomics are unordered: not bitwise, nor the counts)
        assert inc[1:4] == full[1:4]
        assert 0 < inc[4] <= full[4]  # (a clean node's repeated collider hit is not counted again)
        assert np.array_equal(inc[0], full[0])
    else:  # (GPU_DIVERGES)
        assert _intersection_free(inc[0], s) and _intersection_free(full[0], s)
    assert np.mean(clean) > 0.3



def test_incremental_passes_without_colliders_give_exactly_the_full_result(device):
    """The same without any collider (the dirty flags then come from apply_corrections): a
    small sheet dropped 3 cm onto a sheet pinned at its corners rests on it after many
    continuous hits and up to 4 collision iterations per substep; incremental and full
    passes end at the same positions, with the same hits and passes."""
    n = 12
    g, t = grid(n, 0.4)
    lo = np.stack([g[:, 0] - 0.2, 0.5 + 0.0 * g[:, 0], g[:, 2] - 0.2], 1).astype(np.float32)
    g2, t2 = grid(8, 0.2)
    up = np.stack([g2[:, 0] - 0.1, 0.53 + 0.0 * g2[:, 0], g2[:, 2] - 0.1], 1).astype(np.float32)
    out = []
    for inc in (False, True):
        sc = SceneSpec(cloths=[ClothSpec("low", lo.copy(), t, pin_indices=[0, n - 1, n * (n - 1), n * n - 1]),
                               ClothSpec("up", up.copy(), t2)], colliders=[])
        sc.collision.incremental = inc
        s = ClothSolver(sc, device)
        assert s.collisions.colliders is None and s.collisions.incremental == inc
        dt = sc.frame_dt / sc.substeps
        its = []
        for _ in range(120):
            s.step(dt)
            its.append(s.collisions.pass_stats()["collision_iterations"])
        out.append((s.x.numpy(), s.collisions.stats()["ccd_hits"], its))
    (x0, h0, i0), (x1, h1, i1) = out
    assert h0 > 0 and max(i0) > 1
    if device == "cpu":  # (on a GPU float atomics are unordered: not bitwise, nor the counts)
        assert (h1, i1) == (h0, i0)
        assert np.array_equal(x0, x1)
    else:
        assert np.abs(x0 - x1).max() < 1e-2
    assert x1[n * n:, 1].min() > x0[: n * n, 1].min()  # the small sheet rests on the pinned one


def test_edge_register_cap_is_checked(device):
    """A SceneSpec built in code gets the same check as the config: 0 or 128, naming the key."""
    n = 6
    g, t = grid(n, 0.2)
    v = np.stack([g[:, 0], 0.3 + 0.0 * g[:, 0], g[:, 2]], 1).astype(np.float32)
    sc = SceneSpec(cloths=[ClothSpec("c", v, t)], colliders=[])
    sc.collision.edge_max_registers = 100
    with pytest.raises(ValueError, match="collision.edge_max_registers"):
        ClothSolver(sc, device)
    sc.collision.edge_max_registers = 128
    import wick.solver.cloth.collisions_bridson2002 as br

    assert ClothSolver(sc, device).collisions._edge_kernel is br.edge_contacts_capped


@pytest.mark.parametrize("capacity", [64, 12], ids=["kept", "overflowing"])
def test_candidate_lists_give_exactly_the_bvh_result(device, capacity):
    """CollisionParams.candidate_lists: the later contact passes of a substep read the
    candidates kept by its first pass instead of walking the BVH. The folding wet sheet
    (self contacts, CCD hits, fail-safe reverts, wet bonds, the ground) ends where the BVH
    walks put it, bit for bit on the CPU, with the same hits, reverts and passes; most later
    passes read the lists, kept across passes and substeps. A capacity too small for the
    folded sheet overflows lists: those passes walk the BVH again, with the same result."""
    from test_cloth_nosync import _buckling_sheet
    from wick.solver.cloth.solver import ClothSolver

    out = []
    for lists in (False, True):
        s, _, dt = _buckling_sheet(device)
        s.scene.collision.candidate_lists = lists
        s.scene.collision.list_capacity = capacity
        s = ClothSolver(s.scene, device)
        assert s.collisions.lists == lists and (s.collisions.dirty_bvh is None) == lists
        x, passes, st = _run_passes(s, dt)
        out.append((x, st["failsafe_reverts"], st["ccd_hits"],
                    [(p["collision_iterations"], p["failsafe_passes"]) for p in passes], st))
    walk, kept = out
    assert walk[1] > 0 and walk[2] > 0 and max(p[0] for p in walk[3]) > 1
    st = kept[4]
    total = sum(a + b for a, b in kept[3])
    assert st["list_builds"] + st["list_reads"] == total  # every contact pass counted once
    if capacity == 64:
        assert st["list_overflows"] == 0
        assert st["list_reads"] > 2 * st["list_builds"], st  # (lists kept across passes and substeps)
    else:
        assert st["list_overflows"] > 0 and st["list_reads"] < 2 * st["list_builds"]
    if device == "cpu":  # (on a GPU float atomics are unordered: not bitwise, nor the counts)
        assert kept[1:4] == walk[1:4]
        assert np.array_equal(kept[0], walk[0])
    else:  # (GPU_DIVERGES)
        assert _intersection_free(kept[0], s) and _intersection_free(walk[0], s)


def test_candidate_lists_are_rebuilt_when_a_node_leaves_its_margin(device):
    """A node moved past list_margin beyond its sweep at the lists' build makes the next pass
    walk the BVH again, within a substep or in a later one: a sheet dropped onto a pinned
    one, with a margin of a thousandth of the thickness (rebuilt in most passes) and of five
    thicknesses (kept over many substeps), both give the BVH's result."""
    n = 12
    g, t = grid(n, 0.4)
    lo = np.stack([g[:, 0] - 0.2, 0.5 + 0.0 * g[:, 0], g[:, 2] - 0.2], 1).astype(np.float32)
    g2, t2 = grid(8, 0.2)
    up = np.stack([g2[:, 0] - 0.1, 0.53 + 0.0 * g2[:, 0], g2[:, 2] - 0.1], 1).astype(np.float32)
    out = []
    for lists, margin in ((False, 0.5), (True, 0.001), (True, 5.0)):
        sc = SceneSpec(cloths=[ClothSpec("low", lo.copy(), t, pin_indices=[0, n - 1, n * (n - 1), n * n - 1]),
                               ClothSpec("up", up.copy(), t2)], colliders=[])
        sc.collision.candidate_lists = lists
        sc.collision.list_margin = margin
        s = ClothSolver(sc, device)
        dt = sc.frame_dt / sc.substeps
        for _ in range(120):
            s.step(dt)
        out.append((s.x.numpy(), s.collisions.stats()))
    (x0, s0), (x1, s1), (x2, s2) = out
    assert s0["ccd_hits"] > 0
    assert s1["list_builds"] > 10 * s2["list_builds"] > 0 and s1["list_overflows"] == s2["list_overflows"] == 0
    passes1, passes2 = s1["list_builds"] + s1["list_reads"], s2["list_builds"] + s2["list_reads"]
    if device == "cpu":
        assert passes1 == passes2  # the same trajectory, so the same contact passes
        assert np.array_equal(x0, x1) and np.array_equal(x0, x2)
        assert s1["ccd_hits"] == s2["ccd_hits"] == s0["ccd_hits"]
    else:  # a GPU's float atomics add in another order each run: nearby trajectories
        assert abs(passes1 - passes2) <= 0.02 * passes2
        assert np.abs(x0 - x1).max() < 1e-2 and np.abs(x0 - x2).max() < 1e-2


def test_bisection_ending_early_gives_the_root_of_all_40_halvings(device):
    """cubic_root_in stops once its bracket is two adjacent floats: on random cubics with
    roots from 1e-7 to 1 (and none), the result is bitwise that of 40 halvings."""
    import wick.solver.cloth.collisions_bridson2002 as br

    @wp.func
    def root40(k: wp.vec4, t0: float, t1: float):
        f0 = br.cubic_eval(k, t0)
        f1 = br.cubic_eval(k, t1)
        if f0 == 0.0:
            return t0
        if (f0 > 0.0 and f1 > 0.0) or (f0 < 0.0 and f1 < 0.0):
            return -1.0
        a = t0
        b = t1
        fa = f0
        for _ in range(40):
            m = 0.5 * (a + b)
            fm = br.cubic_eval(k, m)
            if (fa <= 0.0 and fm >= 0.0) or (fa >= 0.0 and fm <= 0.0):
                b = m
            else:
                a = m
                fa = fm
        return b

    @wp.kernel
    def both(k: wp.array(dtype=wp.vec4), iv: wp.array(dtype=wp.vec2), out: wp.array(dtype=wp.vec2)):
        i = wp.tid()
        out[i] = wp.vec2(br.cubic_root_in(k[i], iv[i][0], iv[i][1]), root40(k[i], iv[i][0], iv[i][1]))

    rng = np.random.default_rng(3)
    n = 20000
    r = 10.0 ** rng.uniform(-7.0, 0.0, (n, 3))  # roots of (t - r1)(t - r2)(t - r3) x scale
    sc = 10.0 ** rng.uniform(-12.0, 0.0, n) * rng.choice([-1.0, 1.0], n)
    k = np.stack([sc, -sc * r.sum(1), sc * (r[:, 0] * r[:, 1] + r[:, 1] * r[:, 2] + r[:, 0] * r[:, 2]),
                  -sc * r.prod(1)], 1).astype(np.float32)
    lo = rng.uniform(0.0, 0.5, n) * (rng.random(n) < 0.5)
    iv = np.stack([lo, np.maximum(lo, rng.uniform(0.0, 1.0, n))], 1).astype(np.float32)
    out = wp.zeros(n, dtype=wp.vec2, device=device)
    wp.launch(both, dim=n, inputs=[wp.array(k, dtype=wp.vec4, device=device), wp.array(iv, dtype=wp.vec2, device=device)],
              outputs=[out], device=device)
    o = out.numpy()
    assert (o[:, 1] >= 0.0).sum() > n // 4  # roots were found ...
    assert (o[:, 1] < 0.0).sum() > n // 10  # ... and brackets without one rejected
    assert np.array_equal(o[:, 0], o[:, 1])


def test_bvh_constructor_is_checked_and_changes_no_pair(device):
    """collision.bvh_constructor: a SceneSpec built in code gets the config's check (naming the
    key); a median-split tree finds the same contacts as the default one: the hanging sheet
    folding onto the ground ends where it does with the default tree, to round-off (the pairs
    come in another order, so the averaged corrections round differently)."""
    from test_cloth_nosync import _buckling_sheet

    s, _, dt = _buckling_sheet(device)
    s.scene.collision.bvh_constructor = "octree"
    with pytest.raises(ValueError, match="collision.bvh_constructor"):
        ClothSolver(s.scene, device)
    out = []
    for ctor in ("auto", "median"):
        s.scene.collision.bvh_constructor = ctor
        c = ClothSolver(s.scene, device)
        assert c.collisions.bvh_constructor == (None if ctor == "auto" else ctor)
        for _ in range(60):
            c.step(dt)
        out.append((c.x.numpy(), c.collisions.stats()["ccd_hits"]))
    assert out[0][1] > 0
    if device == "cpu":
        assert np.abs(out[0][0] - out[1][0]).max() < 1e-3
    else:  # (GPU_DIVERGES)
        assert _intersection_free(out[0][0], c) and _intersection_free(out[1][0], c)


def test_bvh_stale_flags_follow_the_boxes(device):
    """The triangle BVHs are refit only where a leaf box changed since their last refit (a
    conditional node on the GPU): the box kernel raises the flag of a BVH exactly when one of
    its boxes differs, the refit clears it, and a pass over the same positions leaves it down."""
    g, t = grid(6, 0.2)
    sc = SceneSpec(cloths=[ClothSpec("sheet", g.copy(), t)], colliders=[])
    sc.collision.skip_unchanged_refits = True  # (without it the box kernel tracks nothing)
    s = ClothSolver(sc, device)
    col = s.collisions
    assert col.incremental and col.dirty_bvh is not None and col.skip_refits
    assert col._stale.numpy().tolist() == [1, 1]  # nothing refit since the build
    col._refit(col.tri_bvh, col.tri_stale)
    col._refit(col.dirty_bvh, col.dirty_stale)
    assert col._stale.numpy().tolist() == [0, 0]
    x = wp.clone(s.x)
    col._boxes(x, x, col._on)  # the same positions (and every node still dirty): no box changes
    assert col._stale.numpy().tolist() == [0, 0]
    xn = x.numpy()
    xn[7, 1] += 1.0e-3
    x1 = wp.array(xn, dtype=wp.vec3, device=device)
    col._boxes(x, x1, col._on)  # one node moves: its triangles' boxes (and their dirty boxes) grow
    assert col._stale.numpy().tolist() == [1, 1]
    col._refit(col.tri_bvh, col.tri_stale)
    assert col._stale.numpy().tolist() == [0, 1]  # each flag is its own BVH's
    col.dirty.zero_()
    col._boxes(x, x1, col._on)  # no dirty node: the dirty boxes become empty, the swept ones stay
    assert col._stale.numpy().tolist() == [0, 1]
    col._refit(col.dirty_bvh, col.dirty_stale)
    col._boxes(x, x1, col._on)
    assert col._stale.numpy().tolist() == [0, 0]


@pytest.mark.parametrize("lists", [False, True], ids=["bvh", "candidate_lists"])
def test_static_test_in_iterations_gives_exactly_the_failsafe_result(device, lists):
    """CollisionParams.static_test_in_iterations: the collision iterations run the fail-safe's
    static edge-triangle test in their own edge walk and flag its hits dirty, so the fail-safe's
    first pass tests only the pairs with a dirty node. The folding wet sheet (self contacts,
    CCD hits, fail-safe reverts, the ground) ends where the fail-safe's full first pass puts it,
    bit for bit on the CPU, with the same reverts and passes; the iterations did find static
    hits (the path ran), and without the switch they count none."""
    from test_cloth_nosync import _buckling_sheet
    from wick.solver.cloth.solver import ClothSolver

    out = []
    for early in (False, True):
        s, _, dt = _buckling_sheet(device)
        s.scene.collision.static_test_in_iterations = early
        s.scene.collision.candidate_lists = lists
        s = ClothSolver(s.scene, device)
        assert s.collisions.early_static == early and s.collisions.lists == lists
        x, passes, st = _run_passes(s, dt)
        out.append((x, st["failsafe_reverts"], st["failsafe_full_reverts"], _passes_seen(passes),
                    st["ccd_hits"], st["iteration_static_hits"], sum(p["failsafe_passes"] == 0 for p in passes)))
    full, early = out
    assert full[6] == 0 and early[6] > 0  # substeps in which nothing was dirty: no fail-safe pass
    assert full[1] > 0 and full[4] > 0 and max(p[1] for p in full[3]) > 1  # reverts happened
    assert full[5] == 0 and early[5] > 0
    if device == "cpu":  # (on a GPU float atomics are unordered: not bitwise, nor the counts)
        assert early[1:5] == full[1:5]
        assert np.array_equal(early[0], full[0])
    else:  # (GPU_DIVERGES)
        assert _intersection_free(early[0], s) and _intersection_free(full[0], s)


def test_static_test_in_iterations_catches_an_edge_landing_flat(device):
    """An edge that sinks onto a pinned triangle parallel to it, its ends beyond the triangle
    and its triangle vertical: no continuous test sees it coming (no coplanar moment before the
    crossing, and edge-edge pairs have no proximity test), so nothing in the collision
    iterations touches its nodes, and only the fail-safe's static test stops it, within
    static_eps. With the static test in the iterations the fail-safe reverts it exactly as its
    full first pass does (same positions, reverts, hits); the iterations' walk found it."""
    A = np.array([[-0.2, 0.0, -0.1], [0.2, 0.0, -0.1], [0.0, 0.0, 0.2]], np.float32)
    B = np.array([[-0.4, 0.01, 0.0], [0.4, 0.01, 0.0], [0.0, 0.31, 0.0]], np.float32)
    t = np.array([0, 1, 2], np.int32)
    out = []
    for early in (False, True):
        sc = SceneSpec(cloths=[ClothSpec("floor", A.copy(), t, pin_indices=np.array([0, 1, 2], np.int32)),
                               ClothSpec("edge", B.copy(), t)], colliders=[])
        sc.collision.static_test_in_iterations = early
        s = ClothSolver(sc, device)
        assert s.collisions.early_static == early
        dt = sc.frame_dt / sc.substeps
        low = []
        for _ in range(200):
            s.step(dt)
            low.append(float(s.x.numpy()[3:5, 1].min()))
        st = s.collisions.stats()
        out.append((s.x.numpy(), st["failsafe_reverts"], st["ccd_hits"], st["iteration_static_hits"], min(low)))
    full, early = out
    eps = float(s.collisions.static_eps)
    assert full[1] > 0 and early[3] > 0 and full[3] == 0
    assert full[4] > 0.5 * eps and early[4] > 0.5 * eps  # held above the triangle, never through it
    if device == "cpu":
        assert early[1:3] == full[1:3]
        assert np.array_equal(early[0], full[0])
