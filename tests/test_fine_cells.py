"""liquid.fine_cells: the liquid's and the boundary's grids in cells of half the largest
support, the list builds over the 125 cells around a particle (solver/neighbors.py
`build_neighbor_list_fine`). The lists hold the same neighbours as over the 27 cells of the
support (exact: tests/test_neighbors.py); here the whole coupled shot, whose sums over the
lists add in the finer cells' order, must be the default's to round-off."""

import os

import numpy as np

from wick.io.sampling import prepare_scene
from wick.solver.simulation import Simulation

from test_coupling_impact import _scene

DEVICE = os.environ.get("WICK_TEST_DEVICE", "cpu")


def _shot(fine: bool, frames: int):
    sc = _scene()
    sc.liquid.fine_cells = fine
    sim = Simulation(prepare_scene(sc), DEVICE)
    lq = sim.liquid
    assert lq.fluid_grid.reach == (2 if fine else 1) and lq.boundary_grid.reach == (2 if fine else 1)
    assert abs(lq.fluid_grid.cell_size * lq.fluid_grid.reach - lq.h_max) < 1e-9
    sim.prime()
    pairs = []
    for _ in range(frames):
        sim.step_frame()
        n = lq.active_count()
        pairs.append((int(lq.fluid_neighbors.count.numpy()[:n].sum()),
                      int(lq.boundary_neighbors.count.numpy()[:n].sum())))
    led = sim.ledger()
    return dict(n=lq.active_count(), x=sim.cloth.x.numpy(), absorbed=led["absorbed"], error=led["error"],
                pairs=pairs)


def test_fine_cells_give_the_default_impact():
    """The ball on the damp hammock (test_coupling_impact), 10 frames through the impact, with
    the 27 cells of the support and with the 125 of half of it: the same liquid count to a few
    particles, the cloth within 2 mm, the absorbed mass within 1 %, the ledger exact in both,
    and neighbour pair counts within 1 % frame by frame (the same lists on the same positions;
    the positions drift apart by round-off only)."""
    a = _shot(False, 10)
    b = _shot(True, 10)
    assert a["error"] < 1e-5 and b["error"] < 1e-5
    assert a["absorbed"] > 0
    assert abs(a["n"] - b["n"]) <= max(3, a["n"] // 100)
    assert np.abs(a["x"] - b["x"]).max() < 2e-3  # [m]
    assert abs(a["absorbed"] - b["absorbed"]) <= 0.01 * a["absorbed"]
    assert sum(p[0] for p in a["pairs"]) > 10000  # (not vacuous: the ball is in the lists)
    for (fa, ba), (fb, bb) in zip(a["pairs"], b["pairs"]):
        assert abs(fa - fb) <= 0.01 * max(fa, 1) and abs(ba - bb) <= 0.01 * max(ba, 100)
