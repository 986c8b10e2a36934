"""The whole device substep is one CUDA graph (issue 7): `Simulation._device_substep` (pore
particles, DFSPH, liquid-cloth CCD, coupling forces, cloth, porous model, compaction) reads
nothing back and allocates nothing, so it is recorded once and replayed; sources check the
liquid capacity on the device; a per-stage recording (profiled benchmark frames) replays
bit for bit like eager launches."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from coupling_stubs import DEVICE, grid_cloth
from nosync_helpers import _no_host_round_trip
from wick.io.sampling import prepare_scene
from wick.solver.simulation import Simulation, _record_stages
from wick.solver.spec import BoxSource, ClothSpec, ColliderSpec, SceneSpec, SphereSource


def _drop_on_hammock(capacity=1500):
    """A 27-particle drop (r0 = 4 mm) thrown at 1 m/s onto a 12 x 12 hammock pinned at its
    corners, 3 cm below: impact, absorption and drips within 30 substeps."""
    v, t = grid_cloth(12, 12, 0.2 / 12, origin=(-0.1, 0.0, -0.1))
    pins = [i for i in range(len(v)) if abs(abs(v[i, 0]) - 0.1) < 1e-6 and abs(abs(v[i, 2]) - 0.1) < 1e-6]
    s = SceneSpec(substeps=8)
    s.liquid.particle_radius = 0.004
    s.liquid.capacity = capacity
    s.sources = [SphereSource(center=(0.0, 0.03, 0.0), radius=0.015, velocity=(0.0, -1.0, 0.0))]
    s.cloths = [ClothSpec(name="sheet", vertices=v, triangles=t, pin_indices=np.asarray(pins, np.int32))]
    sim = Simulation(prepare_scene(s), DEVICE)
    sim.prime()
    return sim


def test_device_substep_reads_nothing_back_and_allocates_nothing():
    if not wp.get_device(DEVICE).is_cpu:
        pytest.skip("eager CUDA launches read the solves' flags by design (LiquidSolver._run_loop); on a GPU "
                    "the substep is the recorded graph (tests/test_gpu_switches.py, tests/test_sph_nosync.py)")
    sim = _drop_on_hammock()
    n0 = sim.liquid.active_count()
    for _ in range(2):
        sim.substep()  # kernels loaded
    for _ in range(36):
        t, dt = sim.time, sim.dt
        sim._control(t, dt)
        with _no_host_round_trip():
            sim._device_substep(dt)
        sim.liquid._after_step(dt)
        sim.time = t + dt
    sim.coupler.flush_diffusion()  # (the concurrent diffusion's last one, as the frame's end runs it)
    led = sim.ledger()
    # the coupling did its work inside the recorded part: liquid went into the cloth
    assert led["absorbed"] > 0.2 * led["injected"]
    np.testing.assert_allclose(sim.cloth.node_liquid_mass.numpy().sum(), led["absorbed"], rtol=1e-5)  # wet weight
    assert sim.liquid.active_count() <= n0
    assert led["error"] < 1e-9


def test_a_liquid_alone_records_one_graph():
    """Without a cloth the substep is one CUDA graph (no parts on side streams): the coupler's
    switches read off, not missing (a missing one failed the capture, so a liquid-only shot
    stepped eagerly on a GPU)."""
    s = SceneSpec(substeps=2)
    s.liquid.capacity = 50
    s.sources = [BoxSource(name="tank", lower=(0.0, 0.0, 0.0), upper=(0.05, 0.05, 0.05))]
    sim = Simulation(prepare_scene(s), DEVICE)
    assert not sim.coupler.has_cloth
    assert sim._multi_graph() is None
    assert not sim.coupler.overlap_prep and sim.coupler._prep_stream is None


def test_sources_check_the_capacity_on_the_device():
    """A source larger than the capacity: what fits is stored and counted in the ledger, the
    frame ends with an error naming the source, the capacity and what it needs."""
    s = SceneSpec(substeps=2)
    s.liquid.particle_radius = 0.01
    s.liquid.capacity = 50
    s.sources = [BoxSource(name="tank", lower=(0.0, 0.0, 0.0), upper=(0.1, 0.1, 0.1), start_time=0.01)]
    s.colliders = [ColliderSpec("floor", "plane", center=(0, 0, 0), normal=(0, 1, 0), size=1.0)]
    sim = Simulation(prepare_scene(s), DEVICE)
    sim.prime()
    assert sim.liquid.active_count() == 0  # starts after t = 0
    with pytest.raises(RuntimeError) as e:
        sim.step_frame()
    msg = str(e.value)
    assert "capacity is 50" in msg and "tank" in msg and "at least 125" in msg
    assert sim.liquid.active_count() == 50
    m = sim.liquid.mass.numpy()[:50].astype(np.float64)
    assert float(sim.liquid.emitted_mass.numpy()[0]) == pytest.approx(m.sum(), rel=1e-12)
    assert sim.ledger()["error"] < 1e-12


def test_per_stage_recording_replays_bitwise_like_eager():
    if not wp.get_device(DEVICE).is_cpu:
        pytest.skip("bitwise replay is checked on the CPU (deterministic launches)")

    def tank():
        s = SceneSpec(substeps=10)
        s.liquid.particle_radius = 0.008
        s.liquid.capacity = 600
        s.sources = [SphereSource(center=(0.0, 0.14, 0.0), radius=0.08, velocity=(0.0, -1.5, 0.0))]
        s.colliders = [ColliderSpec("floor", "plane", center=(0, 0, 0), normal=(0, 1, 0), size=1.0)]
        sim = Simulation(prepare_scene(s), DEVICE)
        sim.prime()
        sim.substep()
        return sim

    eager, rec = tank(), tank()
    names = []
    stages = _record_stages(rec.device, lambda mark: rec._device_substep(rec.dt, lambda n: (names.append(n), mark(n))))
    assert [n for n, _ in stages][:-1] == names  # one graph per stage, in order
    assert {"sph_neighbor_search", "sph_density_solve", "cloth_pd_collisions", "porous", "compact"} <= set(names)
    for k in range(30):
        eager.substep()
        t, dt = rec.time, rec.dt
        rec._control(t, dt)
        for _, g in stages:
            wp.capture_launch(g)
        rec.time = t + dt
    for name in ("x", "v", "density", "kappa", "kappa_v", "ids", "count"):
        assert np.array_equal(getattr(eager.liquid, name).numpy(), getattr(rec.liquid, name).numpy()), name
    assert eager.liquid.x.numpy()[: eager.liquid.active_count(), 1].min() > 0.0  # it landed on the floor


def test_a_failed_capture_falls_back_to_eager_without_losing_the_substep(monkeypatch):
    """If recording the substep graph fails (a driver without some graph feature), the run
    warns once, steps eagerly from then on, and the substep being recorded is still done:
    the result equals a run that never tried graphs."""
    eager, sim = _drop_on_hammock(), _drop_on_hammock()

    class Broken:
        def __init__(self, *a, **k):
            pass

        def __enter__(self):
            raise RuntimeError("no graphs here")

        def __exit__(self, *a):
            return False

    monkeypatch.setattr(sim, "_graph_path", lambda: sim.use_graphs and sim.graph_ok)
    monkeypatch.setattr(wp, "is_conditional_graph_supported", lambda: True)
    monkeypatch.setattr(wp, "ScopedCapture", Broken)
    with pytest.warns(RuntimeWarning, match="capture failed.*no graphs here"):
        for _ in range(6):
            sim.substep()  # 1st: eager warm-up, 2nd: the capture fails -> eager, then eager
    for _ in range(6):
        eager.substep()
    assert not sim.graph_ok
    for name in ("x", "v", "mass", "count"):
        assert np.array_equal(getattr(sim.liquid, name).numpy(), getattr(eager.liquid, name).numpy()), name
    assert np.array_equal(sim.cloth.x.numpy(), eager.cloth.x.numpy())
