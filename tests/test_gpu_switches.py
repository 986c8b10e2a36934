"""The GPU speed switches on a CUDA device (skipped without one, as in CI): each must give the
result of the default path. On the CPU they are bitwise no-ops (test_neighbors.py,
test_coupling_impact.py); here the lanes, tile reductions and side streams really run.

Run on a GPU machine: WICK_TEST_DEVICE=cuda:0 pytest tests/test_gpu_switches.py"""

import numpy as np
import pytest
import warp as wp

from wick.io.sampling import prepare_scene
from wick.solver.neighbors import NeighborList, UniformGrid
from wick.solver.simulation import Simulation

from test_coupling_impact import _scene

cuda = pytest.mark.skipif(not wp.is_cuda_available(), reason="needs a CUDA device")


@cuda
def test_cooperative_and_laned_lists_on_cuda_are_the_thread_lists():
    """32 lanes per query point and a tile scan (cooperative lists), 2, 4 and 8 lanes of a warp
    and a shuffle scan (liquid.list_lanes): the same lists in the same order (exact), also
    where rows overflow (width 24)."""
    rng = np.random.default_rng(11)
    cap, n = 20000, 18000
    x = rng.uniform(0.0, 0.6, size=(cap, 3)).astype(np.float32)
    h = rng.uniform(0.04, 0.06, size=cap).astype(np.float32)
    d = wp.get_device("cuda:0")
    xd, hd = wp.array(x, dtype=wp.vec3, device=d), wp.array(h, dtype=wp.float32, device=d)
    cnt = wp.array([n], dtype=wp.int32, device=d)
    grid = UniformGrid(cap, cell_size=float(h.max()), device=d)
    grid.build(xd, cnt)
    for width in (48, 24):
        out = []
        for coop, lanes in ((False, 0), (True, 0), (False, 2), (False, 4), (False, 8)):
            nl = NeighborList(cap, width, device=d, cooperative=coop, lanes=lanes)
            nl.build(xd, hd, cnt, grid, xd, hd, exclude_self=True)
            c = nl.count.numpy()[:n]
            lst = nl.list.numpy().reshape(width, nl.stride).T[:n]
            out.append((c, np.where(np.arange(width)[None, :] < c[:, None], lst, -1), int(nl.overflow.numpy()[0])))
        for k in range(1, len(out)):
            np.testing.assert_array_equal(out[0][0], out[k][0])
            np.testing.assert_array_equal(out[0][1], out[k][1])
            assert out[0][2] == out[k][2]
        assert out[0][0].sum() > 5 * n
        if width == 24:
            assert out[0][2] > 24  # the narrow rows overflow


@cuda
def test_switches_on_cuda_give_the_default_impact():
    """The ball on the damp hammock (test_coupling_impact) on CUDA, every switch off and on:
    cooperative walks and lists, laned pore walks, pressure iterations and cloth gathers,
    concurrent lists and contacts, 128-thread edge blocks (256 off),
    64-thread node blocks, incremental contact passes, the edge tests capped at 128 registers,
    candidate lists. Tile sums add in another order
    and float atomics are unordered, so not bitwise: the same to round-off, the ledger exact."""
    out = []
    for on in (False, True):
        sc = _scene()
        sc.coupling.cooperative_walks = on
        sc.liquid.cooperative_lists = on
        sc.liquid.concurrent_lists = on
        sc.collision.concurrent_contacts = on
        sc.collision.edge_block_dim = 128 if on else 256
        sc.cloth.node_block_dim = 64 if on else 256
        sc.collision.incremental = on  # (under graph capture: the conditional refit of the dirty BVH)
        sc.collision.edge_max_registers = 128 if on else 0
        sc.collision.candidate_lists = on  # (under graph capture: the conditional refit of the lists' builds)
        sc.coupling.pore_pair_lists = on  # (under graph capture: the conditional rebuild of the pore pair lists)
        sc.coupling.pore_walk_lanes = 8 if on else 0  # (warp-shuffle lanes against the tiled walks)
        sc.coupling.liquid_walk_lanes = 8 if on else 0
        sc.liquid.solver_lanes = 4 if on else 1  # (the laned pressure iterations)
        sc.cloth.gather_lanes = 8 if on else 1  # (the laned PD and strain-limiting gathers)
        sim = Simulation(prepare_scene(sc), "cuda:0")
        sim.prime()
        for _ in range(14):
            sim.step_frame()
        assert sim.graph_ok  # the fork / join and the tiled launches were captured
        led = sim.ledger()
        assert led["error"] < 1e-5
        out.append((sim.liquid.active_count(), sim.cloth.x.numpy(), led["absorbed"]))
    (n0, x0, a0), (n1, x1, a1) = out
    assert abs(n0 - n1) <= max(3, n0 // 50)
    assert np.abs(x0 - x1).max() < 5e-3  # [m]
    assert abs(a0 - a1) <= 0.02 * max(a0, 1e-9)


@cuda
def test_skipped_refits_on_cuda_give_the_default_impact():
    """collision.skip_unchanged_refits (without candidate lists, which refit on their own
    condition): the conditional refits, nested three deep in the fail-safe loop, are captured
    (no fall-back to eager launches) and give the default's impact to round-off."""
    out = []
    for on in (False, True):
        sc = _scene()
        sc.collision.skip_unchanged_refits = on
        sim = Simulation(prepare_scene(sc), "cuda:0")
        assert sim.cloth.collisions.skip_refits is on and not sim.cloth.collisions.lists
        sim.prime()
        for _ in range(14):
            sim.step_frame()
        assert sim.graph_ok
        assert sim.ledger()["error"] < 1e-5
        out.append((sim.liquid.active_count(), sim.cloth.x.numpy()))
    (n0, x0), (n1, x1) = out
    assert abs(n0 - n1) <= max(3, n0 // 50)
    assert np.abs(x0 - x1).max() < 5e-3  # [m]


@cuda
def test_deterministic_records_fit_in_heavy_boundary_contact(tmp_path):
    """shot.deterministic on CUDA, eager launches (where Warp checks its record buffers): a slab
    of water on a floor has about 3 boundary reactions per liquid slot. As float atomics
    (Warp's one record per slot) Warp refuses the launch (inside a CUDA graph it would drop the
    records silently); in fixed point (solver/determinism.py) two frames run."""
    from test_reliability_deterministic import _pool_run

    bad = _pool_run(tmp_path, True, "cuda:0", "unbounded", 2)
    assert "raised" in bad and "WarpDeterminismError" in bad["raised"][0], bad
    good = _pool_run(tmp_path, True, "cuda:0", "bounded", 2)
    assert "ran" in good and int(good["ran"][0]) > 1000, good


@cuda
def test_diffusion_interval_is_captured_and_replays_like_eager_launches():
    """porous.diffusion_interval = 4 on CUDA: the diffusion behind a conditional node of the
    substep's graph (a device clock) gives what eager launches give, whose diffusion kernels
    return at once in three substeps of four (float atomics are unordered: the same to
    round-off, the clock the same, the ledger exact)."""
    out = []
    for graphs in (True, False):
        sc = _scene()
        sc.porous.diffusion_interval = 4
        sim = Simulation(prepare_scene(sc), "cuda:0")
        sim.use_graphs = graphs
        sim.prime()
        for _ in range(14):
            sim.step_frame()
        assert sim.graph_ok and (sim._graph is not None) == graphs
        led = sim.ledger()
        assert led["error"] < 1e-5
        out.append((sim.cloth.x.numpy(), led["absorbed"], int(sim.coupler.diffusion_clock.numpy()[0])))
    (x0, a0, c0), (x1, a1, c1) = out
    assert c0 == c1
    assert np.abs(x0 - x1).max() < 5e-3  # [m]
    assert abs(a0 - a1) <= 0.02 * max(a0, 1e-9)


@cuda
def test_concurrent_cloth_graphs_on_two_streams_replay_like_eager_launches():
    """coupling.concurrent_cloth on CUDA: the substep as four graphs, the cloth's on a second
    stream beside the liquid's (Simulation._record_parts), gives what eager launches in turn
    give (float atomics are unordered: the same to round-off, the ledger exact); and it stays
    within the tolerance of tests/test_coupling_impact.py's shot of the serial order."""
    out = []
    for graphs, concurrent in ((True, True), (False, True), (True, False)):
        sc = _scene()
        sc.coupling.concurrent_cloth = concurrent
        sim = Simulation(prepare_scene(sc), "cuda:0")
        assert sim.concurrent_cloth is concurrent and (sim._cloth_stream is not None) == concurrent
        sim.use_graphs = graphs
        sim.prime()
        for _ in range(14):
            sim.step_frame()
        assert sim.graph_ok
        if graphs and concurrent:
            assert isinstance(sim._graph, list) and len(sim._graph) == 4  # pre, cloth, liquid, post
        led = sim.ledger()
        assert led["error"] < 1e-5
        out.append((sim.liquid.active_count(), sim.cloth.x.numpy(), led["absorbed"]))
    (n0, x0, a0), (n1, x1, a1), (n2, x2, a2) = out
    assert abs(n0 - n1) <= max(3, n0 // 50)
    assert np.abs(x0 - x1).max() < 5e-3  # [m]
    assert abs(a0 - a1) <= 0.02 * max(a0, 1e-9)
    assert np.abs(x0 - x2).max() < 1e-2  # [m]: one substep's lag of the liquid's force
    assert abs(a0 - a2) <= 0.05 * max(a2, 1e-9)


def _switch_shot(configure, graphs: bool, frames: int):
    """The damp-hammock impact on CUDA with `configure(scene)` applied, `frames` frames with
    CUDA graphs or eager launches; the graphs recorded (or eager on purpose) and the ledger
    exact. Returns (sim, ledger)."""
    sc = _scene()
    configure(sc)
    sim = Simulation(prepare_scene(sc), "cuda:0")
    sim.use_graphs = graphs
    sim.prime()
    for _ in range(frames):
        sim.step_frame()
    assert sim.graph_ok and (sim._graph is not None) == graphs
    led = sim.ledger()
    assert led["error"] < 1e-5
    return sim, led


def _assert_same_shots(out):
    """(particles left, cloth positions, absorbed mass) of each run against the first's: the same
    shot to round-off (float atomics are unordered)."""
    n0, x0, a0 = out[0][:3]
    for n1, x1, a1 in (o[:3] for o in out[1:]):
        assert abs(n0 - n1) <= max(3, n0 // 50)
        assert np.abs(x0 - x1).max() < 5e-3  # [m]
        assert abs(a0 - a1) <= 0.02 * max(a0, 1e-9)


@cuda
def test_concurrent_diffusion_on_cuda_gives_the_serial_frames():
    """porous.concurrent_diffusion on CUDA: each substep's diffusion on a second stream beside
    the next liquid step (a graph of its own, Simulation._beside_liquid_parts), then the
    frame's last one at the frame's end: the serial shot to round-off (float atomics are
    unordered), graphs and eager launches alike, the ledger exact."""
    out = []
    for graphs, concurrent in ((True, False), (True, True), (False, True)):
        sim, led = _switch_shot(lambda sc: setattr(sc.porous, "concurrent_diffusion", concurrent), graphs, 14)
        assert (sim.coupler._diffusion_stream is not None) == concurrent
        out.append((sim.liquid.active_count(), sim.cloth.x.numpy(), led["absorbed"]))
    _assert_same_shots(out)


@cuda
def test_overlapped_cloth_prep_on_cuda_gives_the_serial_frames():
    """coupling.overlap_cloth_prep on CUDA: the wet bonds' search and CCD pass 1's mesh as a
    graph on a second stream beside the liquid step's, CCD pass 2's mesh forked beside (A3)'s
    share inside the last graph (Simulation._beside_liquid_parts), gives the serial shot (one
    graph) to round-off (float atomics are unordered), and eager launches alike; the ledger exact."""
    out = []

    def switch(sc, overlap):
        sc.coupling.overlap_cloth_prep = overlap
        sc.porous.concurrent_diffusion = False  # (it records the parts too; on by default since the 22nd session)

    for graphs, overlap in ((True, False), (True, True), (False, True)):
        sim, led = _switch_shot(lambda sc: switch(sc, overlap), graphs, 18)
        assert (sim.coupler._prep_stream is not None) == overlap
        if graphs:
            assert isinstance(sim._graph, list) == overlap  # (None, side, main, post) against one graph
        out.append((sim.liquid.active_count(), sim.cloth.x.numpy(), led["absorbed"], int(sim.coupler.ccd.hits.numpy()[0])))
    assert out[0][3] > 0
    _assert_same_shots(out)


@cuda
def test_side_part_after_the_lists_on_cuda_gives_the_same_frames():
    """coupling.side_after_lists on CUDA: the concurrent diffusion and the overlapped cloth
    preparation replayed on their stream after the liquid's grids and lists (the parts lists,
    side, solves, post of Simulation._beside_liquid_parts) give the shot of the side part
    beside the whole liquid step to round-off (float atomics are unordered); the ledger exact."""
    out = []
    for after in (False, True):
        def switch(sc, after=after):
            sc.coupling.side_after_lists = after
        sim, led = _switch_shot(switch, True, 18)
        assert isinstance(sim._graph, list) and (sim._graph[0] is not None) == after
        out.append((sim.liquid.active_count(), sim.cloth.x.numpy(), led["absorbed"], int(sim.coupler.ccd.hits.numpy()[0])))
    assert out[0][3] > 0
    _assert_same_shots(out)
