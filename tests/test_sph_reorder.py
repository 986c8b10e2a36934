"""Particles sorted by cell (issue 7): `LiquidSolver.reorder_by_cell` permutes the active
particles into the Z-order of their grid cells so the DFSPH neighbour loops read nearby memory.

* every per-particle array (the liquid's own and the registered slot arrays of other modules)
  is permuted with the same permutation: indexed by id, nothing changes, bit for bit;
  `compact()` moves the registered arrays with their particles too;
* the reorder needs no host read and no allocation, and a recorded graph of it replays like
  the eager launches (the CUDA-graph contract of tests/test_sph_nosync.py);
* a coupled run (liquid + cloth + porous model) with reordering every substep gives the same
  particles (by id) as without, to float round-off, and the same mass ledger;
* the memory coherence property itself: on a shuffled block the neighbours of a particle
  sit far closer in memory after the reorder;
* a checkpoint taken between reorders continues bit for bit like the uninterrupted run.
"""

from __future__ import annotations

import os
import warnings

import numpy as np
import pytest
import warp as wp

from coupling_stubs import grid_cloth
from nosync_helpers import _no_host_round_trip
from wick.io.sampling import prepare_scene
from wick.solver.liquid import LiquidSolver
from wick.solver.neighbors import MORTON_BITS
from wick.solver.simulation import Simulation
from wick.solver.spec import (BoxSource, ClothMaterial, ClothSpec, ColliderSpec, LiquidParams, SceneSpec,
                              SphereSource)
from wick.solver.sph import dfsph_bender2017 as dfsph

DEVICE = os.environ.get("WICK_TEST_DEVICE", "cpu")
DT = 1.0 / 24.0 / 16.0

BUILTIN = ("x", "v", "x_old", "mass", "radius", "density", "drip_age", "kappa", "kappa_v", "ids", "remove_flag")
"""Every per-particle array of the liquid that carries information past `compact`."""


def _block(n_side: int, capacity: int, r0: float = 0.01, interval: int = 0) -> LiquidSolver:
    """A cube of n_side^3 particles on the 2 r0 lattice resting on a floor."""
    e = 2.0 * r0 * n_side
    scene = prepare_scene(SceneSpec(
        liquid=LiquidParams(particle_radius=r0, capacity=capacity, reorder_interval=interval),
        sources=[BoxSource(lower=(0.0013, 0.02, -0.0021), upper=(0.0013 + e, 0.02 + e, -0.0021 + e))],
        colliders=[ColliderSpec("floor", "plane", center=(0, 0, 0), normal=(0, 1, 0), size=1.0)]))
    ls = LiquidSolver(scene, DEVICE)
    ls.emit_sources(0.0, DT)
    assert ls.active_count() == n_side ** 3
    return ls


def _host(ls, name):
    return getattr(ls, name).numpy().copy()


def _shuffle(ls, rng, extra=()):
    """Random distinct per-particle values in every array, then a random slot permutation."""
    n = ls.active_count()
    C = ls.capacity
    vals = {
        "v": rng.normal(size=(C, 3)), "x_old": rng.normal(size=(C, 3)), "mass": rng.uniform(1e-4, 1e-3, C),
        "density": rng.uniform(900, 1100, C), "drip_age": rng.uniform(-1, 1, C), "kappa": rng.normal(size=C),
        "kappa_v": rng.normal(size=C), "remove_flag": rng.integers(0, 2, C),
    }
    vals["remove_flag"][n:] = 0  # free slots are always clean
    for name, val in vals.items():
        arr = getattr(ls, name)
        arr.assign(np.asarray(val, dtype=arr.numpy().dtype))
    perm = rng.permutation(n)
    for name in BUILTIN + tuple(extra):
        arr = getattr(ls, name) if isinstance(name, str) else name
        h = arr.numpy().copy()
        h[:n] = h[:n][perm]
        arr.assign(h)


def _registered(ls, rng):
    C = ls.capacity
    arrays = [wp.array(rng.normal(size=C).astype(np.float32), dtype=wp.float32, device=DEVICE),
              wp.array(rng.normal(size=C), dtype=wp.float64, device=DEVICE),
              wp.array(rng.integers(-10 ** 6, 10 ** 6, C).astype(np.int32), dtype=wp.int32, device=DEVICE),
              wp.array(rng.normal(size=(C, 3)).astype(np.float32), dtype=wp.vec3, device=DEVICE)]
    for a in arrays:
        ls.register_slot_array(a)
    return arrays


def _by_id(ls, arrays):
    """{id: values} of the active particles for each array, as arrays sorted by id."""
    n = ls.active_count()
    ids = ls.ids.numpy()[:n]
    o = np.argsort(ids)
    out = [ids[o]]
    for a in arrays:
        h = (getattr(ls, a) if isinstance(a, str) else a).numpy()
        out.append(h[:n][o])
    return out


def _morton_np(x, cell):
    c = np.floor(x / cell).astype(np.int64) & ((1 << MORTON_BITS) - 1)
    code = np.zeros(len(x), np.int64)
    for b in range(MORTON_BITS):
        for axis in range(3):
            code |= ((c[:, axis] >> b) & 1) << (3 * b + axis)
    return code


def test_reorder_permutes_every_array_consistently(device):
    rng = np.random.default_rng(7)
    ls = _block(7, capacity=400)  # 343 active + free slots that must stay untouched
    regs = _registered(ls, rng)
    _shuffle(ls, rng, extra=regs)
    n = ls.active_count()
    names = [a for a in BUILTIN if a != "ids"] + regs
    before = _by_id(ls, names)
    slots_before = [(getattr(ls, a) if isinstance(a, str) else a).numpy()[n:].copy() for a in BUILTIN + tuple(regs)]
    x_before = _host(ls, "x")[:n]
    ls.reorder_by_cell()
    assert ls.active_count() == n
    after = _by_id(ls, names)
    assert np.array_equal(before[0], after[0])  # the same ids: a permutation, nothing lost or doubled
    for name, b, a in zip(["ids"] + names, before, after):
        assert np.array_equal(b, a), name  # indexed by id nothing changed, bit for bit
    for name, b, arr in zip(BUILTIN + tuple(regs), slots_before, BUILTIN + tuple(regs)):
        a = (getattr(ls, arr) if isinstance(arr, str) else arr).numpy()[n:]
        assert np.array_equal(a, b), f"free slots of {name} touched"
    # the new order is the Z-order of the cells, ties in the old slot order (stable sort)
    x = _host(ls, "x")[:n]
    code = _morton_np(x, ls.fluid_grid.cell_size)
    assert np.all(np.diff(code) >= 0)
    old_slot = {tuple(p): i for i, p in enumerate(x_before)}
    src = np.array([old_slot[tuple(p)] for p in x])
    same = np.diff(code) == 0
    assert np.all(np.diff(src)[same] > 0)
    assert not np.array_equal(src, np.arange(n))  # the shuffled block did move


def test_compact_moves_registered_arrays_with_their_particles(device):
    rng = np.random.default_rng(3)
    for interval in (0, 1):  # compaction alone, and compaction followed by the reorder
        ls = _block(6, capacity=300, interval=interval)
        regs = _registered(ls, rng)
        _shuffle(ls, rng, extra=regs)
        flags = ls.remove_flag.numpy()
        n = ls.active_count()
        keep_ids = np.sort(ls.ids.numpy()[:n][flags[:n] == 0])
        names = [a for a in BUILTIN if a not in ("ids", "remove_flag")] + regs
        before = _by_id(ls, names)
        ls.compact()
        assert ls.active_count() == len(keep_ids) < n
        after = _by_id(ls, names)
        assert np.array_equal(after[0], keep_ids)
        sel = np.isin(before[0], keep_ids)
        for name, b, a in zip(names, before[1:], after[1:]):
            assert np.array_equal(b[sel], a), (interval, name)
        assert not ls.remove_flag.numpy().any()


def test_reorder_needs_no_host_and_replays_from_a_graph_like_eager(device):
    eager, graph = _block(7, 400), _block(7, 400)
    for ls in (eager, graph):
        ls.register_slot_array(wp.zeros(ls.capacity, dtype=wp.float64, device=DEVICE))
        _shuffle(ls, np.random.default_rng(11), extra=[ls._slot_arrays[0][0]])
        ls.reorder_by_cell()  # kernels loaded
        _shuffle(ls, np.random.default_rng(12), extra=[ls._slot_arrays[0][0]])
    with _no_host_round_trip():  # no read back, no synchronisation, no allocation
        eager.reorder_by_cell()
        eager.compact()  # compaction + registered arrays + (interval 0: no reorder)
    eager.reorder_interval = 1
    with _no_host_round_trip():
        eager.compact()  # with the reorder
    if wp.get_device(device).is_cpu:  # (eager CUDA reads the 4-byte schedule flag)
        eager.reorder_interval = 3
        with _no_host_round_trip():
            eager.compact()  # the device schedule and its conditional reorder (of an already
            eager.compact()  # sorted block: the stable sort leaves it as it is)
    eager.reorder_interval = 1
    if not wp.get_device(device).is_cpu:
        return
    ids_before = _host(graph, "ids")
    with wp.ScopedCapture(device=graph.device, force_module_load=False) as cap:
        graph.reorder_by_cell()
        graph.compact()
    g = cap.graph
    graph.reorder_interval = 1
    with wp.ScopedCapture(device=graph.device, force_module_load=False) as cap2:
        graph.compact()
    assert np.array_equal(graph.ids.numpy(), ids_before)  # recorded, not run
    wp.capture_launch(g)
    wp.capture_launch(cap2.graph)
    for name in BUILTIN + ("count",):
        assert np.array_equal(_host(eager, name), _host(graph, name)), name
    assert np.array_equal(eager._slot_arrays[0][0].numpy(), graph._slot_arrays[0][0].numpy())


def _hammock_scene(interval: int) -> SceneSpec:
    """A small pinned, damp cloth under a ball of water already falling onto it (off-centre,
    so that no particle sits on a symmetry axis where round-off decides its way)."""
    size, quads = 0.2, 8
    v, t = grid_cloth(quads, quads, size / quads, origin=(-size / 2, 0.1, -size / 2))
    h = size / 2
    pins = np.asarray([i for i in range(len(v)) if abs(abs(v[i, 0]) - h) < 1e-6 and abs(abs(v[i, 2]) - h) < 1e-6],
                      np.int32)
    s = SceneSpec(substeps=8)
    s.liquid.particle_radius = 0.006
    s.liquid.capacity = 800
    s.liquid.reorder_interval = interval
    s.porous.k_a = 1.0
    s.sources = [SphereSource(center=(0.0131, 0.14, -0.0077), radius=0.035, velocity=(0.0, -1.0, 0.0))]
    mat = ClothMaterial(areal_density=0.1, stretch_stiffness=1.0e3, damping=3.0, thickness=0.003, porosity=0.08)
    s.cloths = [ClothSpec(name="c", vertices=v, triangles=t, pin_indices=pins, material=mat, initial_saturation=0.9)]
    return s


def test_coupled_run_with_reordering_matches_without_to_roundoff(device):
    sims = []
    for interval in (0, 1):
        sim = Simulation(prepare_scene(_hammock_scene(interval)), DEVICE)
        sim.prime()
        sims.append(sim)
    off, on = sims
    n0 = off.liquid.active_count()
    moved = False
    for step in range(10):  # 1.25 frames: the ball lands and the cloth starts absorbing
        for sim in sims:
            sim.substep()
        (ids0, x0, v0, m0), (ids1, x1, v1, m1) = (_by_id(s.liquid, ["x", "v", "mass"]) for s in sims)
        assert np.array_equal(ids0, ids1)
        moved |= not np.array_equal(on.liquid.ids.numpy()[:len(ids1)], off.liquid.ids.numpy()[:len(ids0)])
        # same particles up to the order of float sums (r0 = 6 mm; measured <= 4e-7 m)
        np.testing.assert_allclose(x1, x0, rtol=0, atol=1e-5)
        np.testing.assert_allclose(v1, v0, rtol=0, atol=1e-3)
        np.testing.assert_allclose(m1, m0, rtol=1e-6, atol=0)
        np.testing.assert_allclose(on.cloth.x.numpy(), off.cloth.x.numpy(), rtol=0, atol=1e-5)
        l0, l1 = off.ledger(), on.ledger()
        assert l0["injected"] == l1["injected"]
        total = [sum(led[k] for k in ("free", "in_flight", "absorbed", "killed")) for led in (l0, l1)]
        assert abs(total[0] - total[1]) <= 1e-12 * l0["injected"]  # the same ledger, closed the same
        assert abs(l0["error"] - l1["error"]) <= 1e-12
        for k in ("free", "absorbed"):  # the split moves by absorption round-off only
            assert abs(l0[k] - l1[k]) <= 1e-7 * l0["injected"], k
    assert moved  # the slots really were permuted
    assert off.ledger()["absorbed"] > off.coupler.injected_initial + 1e-4  # absorption happened
    assert on.liquid.active_count() == n0


def _pair_spread(ls):
    """Neighbour lists of the current order: mean and median |i - j| over the pairs, and the
    distinct 32-slot blocks (128 bytes of a float32 array) a warp of 32 queries gathers from."""
    n = ls.active_count()
    wp.launch(dfsph.compute_support, dim=ls.capacity, inputs=[ls.radius, ls.count, 4.0, ls.x, ls.v, ls.mass, ls.rho0],
              outputs=[ls.support, ls.xh, ls.vv], device=ls.device)
    ls.fluid_grid.build(ls.x, ls.count)
    nb = ls.fluid_neighbors
    nb.build(ls.x, ls.support, ls.count, ls.fluid_grid, ls.x, ls.support, exclude_self=True)
    cnt = nb.count.numpy()[:n]
    L = nb.list.numpy().reshape(nb.max_neighbors, nb.stride)
    rows = [L[:cnt[i], i] for i in range(n)]
    d = np.concatenate([np.abs(r - i) for i, r in enumerate(rows)])
    blocks = [len(np.unique(np.concatenate(rows[w:w + 32]) // 32)) for w in range(0, n, 32)]
    return float(d.mean()), float(np.median(d)), float(np.mean(blocks))


def test_neighbours_are_close_in_memory_after_the_reorder(device):
    ls = _block(16, capacity=4096)  # 4096 particles, ~30 neighbours each
    rng = np.random.default_rng(5)
    _shuffle(ls, rng)
    mean0, med0, blocks0 = _pair_spread(ls)
    ls.reorder_by_cell()
    mean1, med1, blocks1 = _pair_spread(ls)
    print(f"\nshuffled: mean |i-j| {mean0:.0f}, median {med0:.0f}, 128-byte blocks per warp {blocks0:.1f}; "
          f"reordered: {mean1:.0f}, {med1:.0f}, {blocks1:.1f}")
    assert mean1 < mean0 / 5.0
    assert med1 < med0 / 30.0
    assert blocks1 < blocks0 / 5.0  # what a GPU warp actually fetches
    # the hashed order of the neighbour grid (a brick of 8 cells along x contiguous, the
    # neighbouring bricks anywhere: neighbors.grid_hash) keeps a particle's pairs far apart:
    # median |i - j| 266 against the Z-order's 23 here. Its warps gather from about as few
    # 128-byte blocks (15.6 against 18.3; 1.5x more with the cell-by-cell hash before the
    # twenty-fourth session), since a warp's 32 queries mostly share one brick row.
    ls.fluid_grid.build(ls.x, ls.count)
    order = ls.fluid_grid.sorted_index.numpy()[:ls.active_count()].copy()
    for name in BUILTIN:
        h = _host(ls, name)
        h[:len(order)] = h[:len(order)][order]
        getattr(ls, name).assign(h)
    _, med_h, blocks_h = _pair_spread(ls)
    assert med_h > 5.0 * med1 and blocks_h < blocks0 / 5.0


def _falling_block(interval):
    scene = prepare_scene(SceneSpec(
        liquid=LiquidParams(particle_radius=0.01, capacity=300, reorder_interval=interval),
        sources=[BoxSource(lower=(0.0013, 0.05, -0.0021), upper=(0.1213, 0.17, 0.1179), velocity=(0.3, -0.5, 0.1))],
        colliders=[ColliderSpec("floor", "plane", center=(0, 0, 0), normal=(0, 1, 0), size=1.0)]))
    ls = LiquidSolver(scene, DEVICE)
    ls.emit_sources(0.0, DT)
    return ls


def test_checkpoint_between_reorders_continues_bitwise(device):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        ref = _falling_block(3)
        for _ in range(5):
            ref.step(DT)
            ref.compact()
        saved = ref.state_dict()
        assert int(saved["reorder_clock"][0]) == 5 % 3  # between two reorders
        for _ in range(5):
            ref.step(DT)
            ref.compact()
        res = _falling_block(3)
        res.load_state_dict(saved)
        for _ in range(5):
            res.step(DT)
            res.compact()
    for name in BUILTIN:
        assert np.array_equal(_host(ref, name), _host(res, name)), name


def test_reorder_schedule_holds_when_compact_is_replayed_from_a_graph(device):
    """Every 3rd compaction reorders, also when `compact` is recorded once and replayed (the
    whole substep is one graph on the GPU): the schedule lives on the device."""
    if not wp.get_device(device).is_cpu:
        pytest.skip("replay compared with eager launches on the CPU")
    eager, graph = _block(6, 300, interval=3), _block(6, 300, interval=3)
    for ls in (eager, graph):
        ls.compact()  # kernels loaded; 1st compaction: reorder
    with wp.ScopedCapture(device=graph.device, force_module_load=False) as cap:
        graph.compact()
    orders = []
    for i in range(7):
        for ls in (eager, graph):
            _shuffle(ls, np.random.default_rng(100 + i))
            ls.remove_flag.zero_()
        before = _host(eager, "ids")
        eager.compact()
        wp.capture_launch(cap.graph)
        for name in BUILTIN:
            assert np.array_equal(_host(eager, name), _host(graph, name)), (i, name)
        orders.append(not np.array_equal(before, _host(eager, "ids")))
    # compactions 2..8: the 4th and 7th reorder
    assert orders == [False, False, True, False, False, True, False]


def test_whole_substep_graph_with_reordering_replays_like_eager(device):
    """The GPU path records the whole device substep (compaction and its reorder included)
    once and replays it (`Simulation._replay_substep`); on the CPU the replay must match the
    eager substeps bit for bit, reorders every 3rd substep included."""
    if not wp.get_device(device).is_cpu:
        pytest.skip("bitwise replay is checked on the CPU (deterministic launches)")

    def tank():  # liquid only: a CPU recording of a coupled substep does not replay the cloth
        # meshes' refits (on the CPU wp.Mesh.refit is a direct host call, outside the recording)
        sc = SceneSpec(substeps=10)
        sc.liquid.particle_radius = 0.008
        sc.liquid.capacity = 600
        sc.liquid.reorder_interval = 3
        sc.sources = [SphereSource(center=(0.0131, 0.14, -0.0077), radius=0.08, velocity=(0.0, -1.5, 0.0))]
        sc.colliders = [ColliderSpec("floor", "plane", center=(0, 0, 0), normal=(0, 1, 0), size=1.0)]
        return Simulation(prepare_scene(sc), DEVICE)

    eager, rec = tank(), tank()
    for sim in (eager, rec):
        sim.prime()
        sim.substep()  # kernels loaded
    with wp.ScopedCapture(device=rec.device, force_module_load=False) as cap:
        rec._device_substep(rec.dt)
    for _ in range(8):
        eager.substep()
        t, dt = rec.time, rec.dt
        rec._control(t, dt)
        wp.capture_launch(cap.graph)
        rec.liquid._after_step(dt)
        rec.time = t + dt
    for name in BUILTIN + ("count",):
        assert np.array_equal(_host(eager.liquid, name), _host(rec.liquid, name)), name
    n = eager.liquid.active_count()
    assert not np.array_equal(np.sort(eager.liquid.ids.numpy()[:n]), eager.liquid.ids.numpy()[:n])  # reordered
