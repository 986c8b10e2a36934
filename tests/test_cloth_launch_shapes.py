"""Two launch shapes of the cloth's loops (issue 7), each of which must keep the physics.

cloth_solver.gather_lanes: the per-node gathers of the PD's global step and of the strain
limiter split over several lanes of a warp (solver/lanes.py): on the CPU the laned kernels
run one lane per node and are the one-thread gathers bit for bit; on a GPU the lanes' sums
are added in another (fixed) order, so the sheet agrees to float rounding.

cloth_solver.persistent_loops: the PD iterations and the strain-limiting passes
of a substep each run in one persistent launch, with grid barriers between the passes
(solver/grid_barrier.py). They must do the per-pass launches' arithmetic in the same order
(bitwise the same on the CPU, where the launch is one thread that does every pass in turn,
and on a GPU, where every pass is spread over the resident blocks), and a barrier that
cannot be met must end the launch and stop the run with a clear error instead of hanging."""

import os

import numpy as np
import pytest
import warp as wp

from wick.solver.cloth.solver import ClothSolver
from wick.solver.health import HealthMonitor, SimulationBlowUp
from wick.solver.spec import ClothMaterial, ClothSpec, CollisionParams, SceneSpec

from cloth_helpers import grid
from test_cloth_nosync import _buckling_sheet


def _stretched_sheet(device, persistent, lanes=8):
    """A sheet pinned at its four corners, released 12 % stretched: PD pulls it back, and the
    strain limiter runs all of its passes (its edges stay off their limits)."""
    n = 16
    v, t = grid(n, 0.5, y=0.5)
    pins = [0, n - 1, n * (n - 1), n * n - 1]
    sc = SceneSpec(cloths=[ClothSpec("s", v, t, material=ClothMaterial(stretch_limit=1.02), pin_indices=pins)],
                   collision=CollisionParams(self_collision=False, ccd=False))
    sc.cloth.persistent_loops = persistent
    sc.cloth.gather_lanes = lanes
    s = ClothSolver(sc, device)
    c = v.mean(axis=0)
    s.x.assign((c + 1.12 * (v - c)).astype(np.float32))  # the rest lengths are those of v
    return s, sc.frame_dt / sc.substeps


def test_persistent_loops_are_the_per_pass_launches(device):
    out, passes = {}, {}
    for persistent in (False, True):
        s, dt = _stretched_sheet(device, persistent, lanes=1)  # (the persistent passes gather with one lane)
        assert s.pd.persistent is persistent and s.strain_limiter.persistent is persistent
        passes[persistent] = []
        for _ in range(6):
            s.step(dt)
            passes[persistent].append(s.strain_limiter.passes_last_substep())
        out[persistent] = s.x.numpy()
    assert passes[True] == passes[False]
    assert max(passes[True]) == 16  # every strain-limit pass ran (the flag read after the barrier)
    x0 = _stretched_sheet(device, False)[0].x.numpy()
    assert np.abs(out[False] - x0).max() > 1e-3  # the solve did move the sheet
    np.testing.assert_array_equal(out[True], out[False])


def test_persistent_folding_sheet_is_the_per_pass_one(device):
    """The folding wet sheet (contacts, reverts, wet bonds, the strain limiter's early exit)
    over 40 substeps: the same positions with one launch per loop as with one per pass,
    bitwise on the CPU. On a GPU the compiler contracts the inlined steps of the persistent
    kernel differently, and the folding's contacts amplify that rounding (as for
    cloth_solver.pd_split, test_cloth_pd): a 1 cm bound there, which a dropped triangle breaks."""
    out = {}
    for persistent in (False, True):
        s, _, dt = _buckling_sheet(device, persistent=persistent)
        assert s.pd.persistent is persistent
        for _ in range(40):
            s.step(dt)
        out[persistent] = s.x.numpy()
    if device == "cpu":
        np.testing.assert_array_equal(out[True], out[False])
    else:
        assert np.abs(out[True] - out[False]).max() < 1e-2


def test_barrier_failure_stops_the_run_naming_the_switch(device):
    """The sticky failure word of the barrier (set by a barrier that timed out) is read with the
    frame's checks, and the check raises naming cloth_solver.persistent_loops."""
    s, dt = _stretched_sheet(device, True)
    mon = HealthMonitor(None, s, None, device)
    assert mon.check(0)["cloth_barrier_timeout"] == 0
    s.grid_barrier.fail.fill_(1)
    with pytest.raises(SimulationBlowUp, match="cloth_solver.persistent_loops"):
        mon.check(0)
    off, _ = _stretched_sheet(device, False)
    assert off.grid_barrier is None  # (no barrier without the persistent loops: nothing to read)
    assert HealthMonitor(None, off, None, device).check(0)["cloth_barrier_timeout"] == 0


@pytest.mark.skipif(os.environ.get("WICK_TEST_DEVICE", "cpu") == "cpu",
                    reason="a barrier that is never met exists only with several blocks (CUDA)")
def test_unmet_barrier_times_out_instead_of_hanging(device):
    """A launch that waits for one block more than it has (a block that never became resident)
    sets the failure word after TIMEOUT_CYCLES and ends; later barriers return at once."""
    s, dt = _stretched_sheet(device, True)
    b = s.grid_barrier
    b.blocks += 1  # the target of every barrier is now one arrival more than the launch has
    s.step(dt)
    wp.synchronize_device(device)
    assert int(b.fail.numpy()[0]) == 1


def test_laned_gathers_are_the_one_thread_gathers(device):
    """gather_lanes 8 (the default) against 1 on the stretched sheet, whose limiter runs every
    pass: bitwise on the CPU (the laned kernels with one lane); on a GPU within 0.2 mm after
    six substeps (the lanes' partial sums added in another order, which the recoil of a sheet
    released 12 % stretched, its limiter never converged, amplifies: 0.049 mm on an H100; a
    dropped lane would leave whole edges' corrections of millimetres out). And on the folding wet sheet over 40 substeps,
    bitwise on the CPU and within the 1 cm that the folding's amplified rounding allows on a GPU."""
    out = {}
    for lanes in (1, 8):
        s, dt = _stretched_sheet(device, False, lanes)
        assert s.pd.laned is (lanes > 1) and s.strain_limiter.laned is (lanes > 1)
        assert s.pd.lanes == (1 if device == "cpu" else lanes)
        for _ in range(6):
            s.step(dt)
        assert s.strain_limiter.passes_last_substep() == 16
        out[lanes] = s.x.numpy()
    x0 = _stretched_sheet(device, False)[0].x.numpy()
    assert np.abs(out[1] - x0).max() > 1e-3
    if device == "cpu":
        np.testing.assert_array_equal(out[8], out[1])
    else:
        assert np.abs(out[8] - out[1]).max() < 2e-4
    fold = {}
    for lanes in (1, 8):
        s, _, dt = _buckling_sheet(device)
        s.pd.laned = s.strain_limiter.laned = lanes > 1
        for _ in range(40):
            s.step(dt)
        fold[lanes] = s.x.numpy()
    if device == "cpu":
        np.testing.assert_array_equal(fold[8], fold[1])
    else:
        assert np.abs(fold[8] - fold[1]).max() < 1e-2
