"""The liquid step never needs the host (issue 7): `LiquidSolver.step` reads nothing back,
allocates nothing, launches the same kernels whatever the solves do (their iteration loops
run on the device), and a step recorded once in a graph (Warp's CPU capture: both DFSPH
loops become conditional nodes) replays bit for bit like the eager launches, iteration
counts and residuals included."""

import os
import warnings

import numpy as np
import pytest
import warp as wp

from nosync_helpers import _count_launches, _no_host_round_trip

from wick.io.sampling import prepare_scene
from wick.solver.liquid import LiquidSolver
from wick.solver.spec import ColliderSpec, LiquidParams, SceneSpec, SphereSource

DEVICE = os.environ.get("WICK_TEST_DEVICE", "cpu")
DT = 1.0 / 24.0 / 20.0


def _ball_on_floor(device):
    """515 particles (r0 = 8 mm) thrown at 1.5 m/s onto a floor 6 cm below: free fall, impact
    and splash within 40 steps, so the solves need from 1 to many iterations."""
    scene = prepare_scene(SceneSpec(
        liquid=LiquidParams(particle_radius=0.008, capacity=600),
        sources=[SphereSource(center=(0.0, 0.14, 0.0), radius=0.08, velocity=(0.0, -1.5, 0.0))],
        colliders=[ColliderSpec("floor", "plane", center=(0, 0, 0), normal=(0, 1, 0), size=1.0)]))
    ls = LiquidSolver(scene, device)
    ls.emit_sources(0.0, DT)
    return ls


def test_step_reads_nothing_back_allocates_nothing_and_launches_the_same(device):
    ls = _ball_on_floor(device)
    ls.step(DT)  # kernels compiled and loaded
    if not wp.get_device(device).is_cpu:
        # On a GPU the step runs from a CUDA graph whose solver loops are conditional nodes;
        # an eager CUDA step reads the solves' flag once per `check_interval` passes by design
        # (LiquidSolver._run_loop). The graph's replay reads nothing back, allocates nothing,
        # and the device still decides the iteration counts.
        g = ls.capture_step(DT)
        its = []
        for _ in range(40):
            with _no_host_round_trip():
                ls.replay_step(g, DT)
            st = ls.stats()
            its.append((st["divergence_iterations"], st["density_iterations"]))
            ls.compact()
        assert len(set(its)) > 1 and max(a + b for a, b in its) > 3
        x = ls.x.numpy()[:ls.active_count()]
        assert x[:, 1].min() > 0.0 and ls.active_count() == 515
        return
    launches, its = [], []
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no CFL warning from inside a step
        for _ in range(40):
            with _no_host_round_trip(), _count_launches(launches):
                launches.append(0)
                ls.step(DT)
            st = ls.stats()  # outside the step: reads the device statistics
            its.append((st["divergence_iterations"], st["density_iterations"]))
            ls.compact()
    # the solves did data-dependent work on the device ...
    assert len(set(its)) > 1 and max(i[1] for i in its) > 2
    # ... while the host launched the same kernels every step (the loops are device loops;
    # on the CPU `wp.capture_while` reads the flag in place), except for the iteration
    # kernels themselves (2 per iteration, counted on the device: the residual, and the
    # pressure increment with the convergence check folded in, dfsph.apply_pressure_laned_checked)
    fixed = [n - 2 * (a + b) for n, (a, b) in zip(launches, its)]
    assert len(set(fixed)) == 1
    x = ls.x.numpy()[:ls.active_count()]
    assert x[:, 1].min() > 0.0 and ls.active_count() == 515  # it landed on the floor, none lost
    print(f"\nwp.launch calls per eager liquid step: {fixed[0]} + 2 per solver iteration")


def test_recorded_step_replays_bitwise_like_eager_launches(device):
    if not wp.get_device(device).is_cpu:
        pytest.skip("bitwise replay is checked on the CPU (deterministic launches)")
    eager, graph = _ball_on_floor(device), _ball_on_floor(device)
    eager.step(DT)
    graph.step(DT)  # same start, kernels loaded
    g = graph.capture_step(DT)  # recorded once, not run
    its_e, its_g = [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for _ in range(40):
            eager.step(DT)
            graph.replay_step(g, DT)
            for ls, its in ((eager, its_e), (graph, its_g)):
                s = ls.stats()
                its.append((s["divergence_iterations"], s["density_iterations"], s["divergence_error"],
                            s["density_error"], s["density_error_max"], s["max_speed"]))
                ls.compact()
    assert its_e == its_g and eager.stats()["steps"] == graph.stats()["steps"] == 41
    assert len({i[:2] for i in its_e}) > 1  # the loops' trip counts changed from step to step
    for name in ("x", "v", "density", "kappa", "kappa_v", "x_old", "ids", "boundary_force"):
        assert np.array_equal(getattr(eager, name).numpy(), getattr(graph, name).numpy()), name
