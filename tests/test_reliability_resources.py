"""Resource checks: exact analytic sample counts, memory estimate vs the arrays a Simulation
really allocates, refusal (exit 2) with estimate and limit, free-memory sources."""

import dataclasses
import textwrap

import numpy as np
import pytest
import warp as wp

from wick.io.sampling import prepare_scene
from wick.pipeline import resources as R
from wick.pipeline.cli import main
from wick.pipeline.config import load_config
from wick.pipeline.scene_builder import build_scene
from wick.solver import spec as S
from wick.solver.sph.sources import box_lattice, sphere_lattice

SHOT = """
shot: {name: res, fps: 24, frame_start: 1, frame_end: 2, substeps: 1, device: cpu}
liquid: {particle_radius: 0.02, capacity: 600}
sources:
  - {type: box, name: block, lower: [-0.08, 0.35, -0.08], upper: [0.08, 0.5, 0.08]}
  - {type: sphere, name: ball, center: [0.3, 0.6, 0], radius: 0.11}
colliders:
  - {type: plane, name: floor, point: [0, 0, 0], normal: [0, 1, 0], size: 1.0}
cloths:
  - name: sheet
    grid: {size: [0.5, 0.5], resolution: [8, 8], center: [0, 0.3, 0]}
output: {usd: false, vdb: {enabled: false}, checkpoint_every: 0}
"""


@pytest.fixture
def shot(tmp_path):
    p = tmp_path / "res.yaml"
    p.write_text(textwrap.dedent(SHOT))
    return p


def _device_bytes(sim) -> int:
    """Bytes of every distinct Warp array reachable from a Simulation's attributes."""
    seen, ptrs = set(), {}

    def walk(o, depth=0):
        if id(o) in seen or depth > 8:
            return
        seen.add(id(o))
        if isinstance(o, wp.array):
            if o.ptr is not None:
                ptrs[o.ptr] = o.size * wp.types.type_size_in_bytes(o.dtype)
            return
        if isinstance(o, (list, tuple)):
            for x in o:
                walk(x, depth + 1)
        elif isinstance(o, dict):
            for x in o.values():
                walk(x, depth + 1)
        elif hasattr(o, "__dict__") and type(o).__module__.startswith("wick"):
            for x in vars(o).values():
                walk(x, depth + 1)

    walk(sim)
    return sum(ptrs.values())


def test_analytic_counts_equal_the_sampler(shot):
    cfg = load_config(shot)
    scene = build_scene(cfg)
    r0 = scene.liquid.particle_radius
    extra = [S.ColliderSpec(name="crate", kind="box", center=(0, 1, 0), half_extents=(0.3, 0.2, 0.11)),
             S.ColliderSpec(name="ball", kind="sphere", center=(0, 1, 0), radius=0.17),
             S.ColliderSpec(name="big", kind="plane", center=(0, -1, 0), normal=(0, 1, 0), size=3.3)]
    raw = dataclasses.replace(scene, colliders=extra, cloths=[dataclasses.replace(c, pore_face=None, pore_bary=None)
                                                               for c in scene.cloths])
    prepared = prepare_scene(raw)
    for c, p in zip(raw.colliders, prepared.colliders):
        assert R.collider_sample_count(c, r0)[0] == len(p.boundary_face), c.name
    e = R.estimate(raw)
    assert e.pore_particles == sum(len(c.pore_face) for c in prepared.cloths)
    assert e.boundary_particles == sum(len(c.boundary_face) for c in prepared.colliders)
    block, ball = scene.sources
    assert R.source_block_count(block, r0) == len(box_lattice(block.lower, block.upper, 2 * r0))
    n_ball = len(sphere_lattice(ball.center, ball.radius, 2 * r0))
    assert abs(R.source_block_count(ball, r0) - n_ball) <= 0.25 * n_ball  # an estimate for spheres


@pytest.mark.parametrize("overrides", [
    [],
    ["liquid.capacity=6000"],
    ["cloths.0.grid.resolution=[24, 24]", "cloths.0.grid.size=[2.0, 2.0]"],
    ["colliders.0.size=3.0"],
])
def test_memory_estimate_bounds_the_real_allocation(shot, overrides):
    from wick.solver.simulation import Simulation

    scene = build_scene(load_config(shot, overrides))
    e = R.estimate(scene)
    sim = Simulation(scene, "cpu")
    sim.prime()
    sim.step_frame()  # anything allocated lazily in the first step counts too
    actual = _device_bytes(sim)
    est = e.device_bytes - R.FIXED_BYTES
    assert actual <= est <= 2.0 * actual, (actual, est, e.breakdown())


def test_refusal_names_estimate_and_limit(shot):
    scene = build_scene(load_config(shot))
    e = R.estimate(scene)
    need = e.device_bytes + e.host_bytes
    R.check_memory(scene, "cpu", limit=need)  # exactly enough: fine
    with pytest.raises(R.ResourceError) as err:
        R.check_memory(scene, "cpu", limit=need - 1)
    msg = str(err.value)
    assert R.format_bytes(need) in msg and R.format_bytes(need - 1) in msg and "liquid capacity 600" in msg
    with pytest.raises(R.ResourceError, match="cuda:0 memory"):
        R.check_memory(scene, "cuda:0", limit=e.device_bytes - 1)  # host part not counted on CUDA


def test_cli_refuses_with_exit_2_before_simulating(shot, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("WICK_MEMORY_LIMIT", "1M")
    out = tmp_path / "out"
    assert main(["run", str(shot), "--out", str(out), "--quiet", "--set", "liquid.capacity=100000"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "needs about" in err and "WICK_MEMORY_LIMIT is 1.00 MiB" in err, err
    assert not out.exists()  # refused before the output folder is touched
    monkeypatch.setenv("WICK_MEMORY_LIMIT", "64G")
    assert main(["run", str(shot), "--out", str(tmp_path / "ok"), "--quiet"]) == 0


def test_available_memory_sources(monkeypatch):
    with open("/proc/meminfo") as f:
        kb = [int(line.split()[1]) for line in f if line.startswith("MemAvailable:")]
    got, label = R.available_memory("cpu")
    assert "MemAvailable" in label and abs(got - kb[0] * 1024) < 256 << 20  # other processes move it a bit

    class FakeCuda:
        name = "Fake GPU"
        free_memory = 8 << 30

    monkeypatch.setattr(wp, "get_device", lambda d=None: FakeCuda())
    got, label = R.available_memory("cuda:0")
    assert got == (8 << 30) - R.CUDA_HEADROOM and "Fake GPU" in label
    monkeypatch.setenv("WICK_MEMORY_LIMIT", "2G")
    assert R.available_memory("cuda:0") == (2 << 30, "WICK_MEMORY_LIMIT")


def test_scene_size_refused_before_sampling(shot):
    cfg = load_config(shot, ["liquid.particle_radius=0.0001", "colliders.0.size=100"])
    with pytest.raises(R.ResourceError, match=r"collider 'floor' 2[45]\d{10}\b"):  # ~(100 m / 0.2 mm)^2 samples
        build_scene(cfg)
    cfg = load_config(shot, ["liquid.capacity=40"])
    with pytest.raises(R.ResourceError, match=r"source 'block' emits a block of 48 particles.*capacity = 40"):
        build_scene(cfg)
    np.testing.assert_equal(R.surface_sample_count(np.zeros((0, 3)), np.zeros((0, 3), int), 0.1), 0)
