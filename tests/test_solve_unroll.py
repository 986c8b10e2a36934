"""liquid.solve_unroll: the DFSPH solves' device loops with several pressure iterations per
pass, the later ones gated on the loop flag (solver/liquid.py `_solve`, the `*_gated` kernels
of dfsph_bender2017.py and (A6)'s gated yield). On the CPU the loops are `wp.capture_while`
as in a CUDA graph with conditional nodes, so the unrolled loop runs here as there: it must
give the same solves, bit for bit, with its empty iterations writing nothing."""

import os

import numpy as np
import pytest

from wick.io.sampling import prepare_scene
from wick.solver.simulation import Simulation

from test_coupling_impact import _scene

DEVICE = os.environ.get("WICK_TEST_DEVICE", "cpu")


def _shot(unroll: int, frames: int, fused: bool = False, peel: bool = False, normals: bool = False):
    sc = _scene()
    sc.liquid.solve_unroll = unroll
    sc.liquid.fused_warm_start = fused
    sc.liquid.fused_normals = normals
    sc.collision.peel_first_iteration = peel
    sim = Simulation(prepare_scene(sc), DEVICE)
    assert sim.liquid.solve_unroll == unroll
    assert sim.liquid._normals_in_warm_start() is normals  # (the scene has surface tension)
    sim.prime()
    graphs = []
    its = []
    for _ in range(frames):
        sim.step_frame()
        its.append(sim.liquid.solve_iterations.numpy().tolist())
    lq = sim.liquid
    n = lq.active_count()
    graphs.append(bool(getattr(sim, "graph_ok", True)))
    return dict(n=n, x=lq.x.numpy()[:n], v=lq.v.numpy()[:n], kappa=lq.kappa.numpy()[:n],
                cloth=sim.cloth.x.numpy(), cloth_v=sim.cloth.v.numpy(), bv=lq.boundary_v.numpy(),
                its=its, residual=lq.solve_residual.numpy(), ledger=sim.ledger(), graph_ok=all(graphs))


@pytest.mark.skipif(DEVICE != "cpu", reason="bitwise on the CPU only (a GPU's float atomics are unordered): "
                    "test_unrolled_solve_loops_on_cuda")
def test_unrolled_solve_loops_give_the_same_shot_bitwise():
    """(and liquid.fused_warm_start: the divergence solve's warm start in the densities' pass;
    collision.peel_first_iteration: the first collision iteration ahead of its loop;
    liquid.fused_normals: the surface normals in the divergence solve's warm-start pass; and
    all of them at once.)
    The ball on the damp hammock through its impact (the compliant pores' yield in every
    iteration) with 1, 2 and 3 iterations per loop pass: the same particles, velocities,
    pressures, cloth and pore velocities, bit for bit, and the same iteration counts and
    residuals; the counts are not all multiples of 2 or 3 (so the gated iterations after a
    stop did run, and wrote nothing)."""
    ref = _shot(1, 10)
    its = [i for f in ref["its"] for i in f]
    assert max(its) >= 2 and any(i % 2 for i in its) and any(i % 3 for i in its)
    for u, fused, peel, normals in ((2, False, False, False), (3, False, False, False), (1, True, False, False),
                                    (1, False, True, False), (1, False, False, True), (2, True, True, True)):
        got = _shot(u, 10, fused, peel, normals)
        assert got["n"] == ref["n"] and got["its"] == ref["its"]
        for k in ("x", "v", "kappa", "cloth", "cloth_v", "bv", "residual"):
            np.testing.assert_array_equal(got[k], ref[k], err_msg=f"{k} with solve_unroll={u}, fused={fused}, peel={peel}, normals={normals}")
        assert got["ledger"] == ref["ledger"]


@pytest.mark.skipif(DEVICE == "cpu", reason="needs WICK_TEST_DEVICE=cuda:0 (the CPU test above is bitwise)")
def test_unrolled_solve_loops_on_cuda():
    """On a GPU (WICK_TEST_DEVICE=cuda:0): two iterations per pass, captured in the substep's
    CUDA graph (conditional nodes), give the default impact to round-off (float atomics are
    unordered there): the same count to a few particles, the cloth within 2 mm, the ledger
    exact."""
    a = _shot(1, 10)
    for b in (_shot(2, 10), _shot(1, 10, fused=True), _shot(1, 10, peel=True), _shot(1, 10, normals=True)):
        assert b["graph_ok"] and a["graph_ok"]
        assert a["ledger"]["error"] < 1e-5 and b["ledger"]["error"] < 1e-5
        assert abs(a["n"] - b["n"]) <= max(3, a["n"] // 100)
        assert np.abs(a["cloth"] - b["cloth"]).max() < 2e-3
