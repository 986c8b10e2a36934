"""cloth_solver.persistent_loops (issue 7): the PD iterations and the strain-limiting passes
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


def _stretched_sheet(device, persistent):
    """A sheet pinned at its four corners, released 12 % stretched: PD pulls it back, and the
    strain limiter runs all of its passes (its edges stay off their limits)."""
    n = 16
    v, t = grid(n, 0.5, y=0.5)
    pins = [0, n - 1, n * (n - 1), n * n - 1]
    sc = SceneSpec(cloths=[ClothSpec("s", v, t, material=ClothMaterial(stretch_limit=1.02), pin_indices=pins)],
                   collision=CollisionParams(self_collision=False, ccd=False))
    sc.cloth.persistent_loops = persistent
    s = ClothSolver(sc, device)
    c = v.mean(axis=0)
    s.x.assign((c + 1.12 * (v - c)).astype(np.float32))  # the rest lengths are those of v
    return s, sc.frame_dt / sc.substeps


def test_persistent_loops_are_the_per_pass_launches(device):
    out, passes = {}, {}
    for persistent in (False, True):
        s, dt = _stretched_sheet(device, persistent)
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
    over 40 substeps: the same positions with one launch per loop as with one per pass."""
    out = {}
    for persistent in (False, True):
        s, _, dt = _buckling_sheet(device, persistent=persistent)
        for _ in range(40):
            s.step(dt)
        out[persistent] = s.x.numpy()
    np.testing.assert_array_equal(out[True], out[False])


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
    off.grid_barrier.fail.fill_(1)  # not read when the persistent loops are off
    assert "cloth_barrier_timeout" in HealthMonitor(None, off, None, device).check(0)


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
