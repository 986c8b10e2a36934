"""`shot.deterministic: true` (Warp's run-to-run deterministic atomics) compiles and runs a
wet-cloth shot. Deterministic mode rewrites every atomic of every kernel and refuses
kernels it cannot rewrite. The emission kernel's capped top-up did that, and it crashed every
shot with cloth, so the mode is exercised here end to end, in a fresh process: the mode
must be set before the solver's kernel modules are created."""

from __future__ import annotations

import json
import subprocess
import sys


SHOT = """
shot: {name: det, fps: 24, frame_start: 1, frame_end: 4, substeps: 4, deterministic: true}
liquid: {particle_radius: 0.006, capacity: 3000}
sources:
  - {type: sphere, name: drop, center: [0.0, 0.06, 0.0], radius: 0.03, velocity: [0.0, -1.0, 0.0]}
cloths:
  - name: sheet
    grid: {size: [0.2, 0.2], resolution: [11, 11], center: [0.0, 0.0, 0.0]}
    pins: {corners: [x0y0, x1y0, x0y1, x1y1]}
"""


def test_deterministic_mode_runs_a_wet_cloth_shot_and_repeats_it(tmp_path):
    cfg = tmp_path / "det.yaml"
    cfg.write_text(SHOT)
    out = tmp_path / "det.json"
    # 3 frames: the drop lands on the sheet and is absorbed (emission, absorption, CCD all run)
    cmd = [sys.executable, "-m", "wick.pipeline.cli", "bench", str(cfg), "--determinism", "3",
           "--device", "cpu", "--json", str(out)]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=1200)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
    det = json.loads(out.read_text())[0]["determinism"]
    assert det["deterministic"] is True
    assert det["particle_count_equal"] == [True] * 3
    assert det["max_abs_dx_liquid_m"] == [0.0] * 3 and det["max_abs_dx_cloth_m"] == [0.0] * 3


def test_deterministic_record_floor_reaches_the_solver_modules():
    """shot.deterministic_max_records is Warp's deterministic_max_records (the floor of every
    deterministic atomic buffer, docs/reliability.md): set with the mode, before the solver's
    modules are created, it is in their resolved options, so the cloth contact kernels get
    buffers of at least that many records per thread; without the mode it is 0. In a fresh
    process, as a shot runs."""
    code = (
        "import warp as wp\n"
        "from wick.pipeline.config import ShotConfig\n"
        "from wick.pipeline.runner import apply_determinism\n"
        "for det in (False, True):\n"
        "    cfg = ShotConfig.model_validate({'shot': {'name': 'd', 'deterministic': det,\n"
        "                                              'deterministic_max_records': 48}})\n"
        "    apply_determinism(cfg)\n"
        "    print('floor', det, wp.config.deterministic_max_records)\n"
        "import wick.solver.cloth.collisions_bridson2002 as m\n"
        "o = wp.get_module(m.__name__).resolve_options(wp.config)\n"
        "print('module', o['deterministic'], o['deterministic_max_records'])\n"
        "from wick.solver.neighbors import UniformGrid\n"
        "print('counting', UniformGrid(8, 0.1, 'cpu').counting)\n"
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "floor False 0" in p.stdout and "floor True 48" in p.stdout
    assert "module 1 48" in p.stdout, p.stdout  # (RUN_TO_RUN = 1)
    # the hashed grids sort by radix in this mode (the counting sort's int atomics would order
    # a bucket's points differently run to run on a GPU)
    assert "counting False" in p.stdout, p.stdout


POOL = """
shot: {name: pool, fps: 24, frame_start: 1, frame_end: 3, substeps: 8, deterministic: %s, device: %s}
liquid: {particle_radius: 0.01, capacity: 1300, max_boundary_neighbors: 40}
sources:
  - {type: box, name: slab, lower: [-0.2, 0.0, -0.2], upper: [0.2, 0.06, 0.2]}
colliders:
  - {type: plane, name: floor, point: [0, 0, 0], normal: [0, 1, 0], size: 1.0}
cloths:
  - name: sheet
    grid: {size: [0.3, 0.3], resolution: [7, 7], center: [0.0, 0.3, 0.0]}
    pins: {corners: [x0y0, x1y0, x0y1, x1y1]}
"""
"""A slab of water resting on a floor, a small sheet above it: every liquid slot of the bottom
layer has tens of boundary neighbours, so the boundary reaction records far more than one
record per slot (Warp's static count) in deterministic mode."""

_BOUNDS = """
import sys, numpy as np, warp as wp
wp.config.quiet = True
from wick.pipeline.config import load_config
from wick.pipeline.runner import apply_determinism
cfg = load_config(sys.argv[1])
apply_determinism(cfg)
import wick.solver.liquid as L
import wick.solver.cloth.collisions_bridson2002 as CB
import wick.solver.sph.dfsph_bender2017 as D
if sys.argv[2] == 'unbounded':  # the negative control: float reactions, Warp's own record counts
    L.is_deterministic = lambda kernel: False
    CB.raise_record_bound = lambda kernel, records: 0
from wick.pipeline.scene_builder import build_scene
from wick.solver.simulation import Simulation
sim = Simulation(build_scene(cfg), cfg.shot.device if cfg.shot.device != 'auto' else 'cpu')
opt = lambda k: int(k.module.resolve_options(wp.config).get('deterministic_max_records', 0))
print('bounds', opt(D.apply_pressure), opt(sim.cloth.collisions._vertex_kernel), opt(sim.cloth.collisions._edge_kernel))
print('fixed', int(sim.liquid.fixed_reactions))
sim.use_graphs = False  # eager: Warp checks its record buffers after every launch
try:
    sim.substep()
    f = sim.liquid.boundary_force.numpy()
    print('reaction', *[repr(float(v)) for v in f.astype(np.float64).sum(axis=0)], repr(float(np.abs(f).max())))
    for _ in range(int(sys.argv[3])):
        sim.step_frame()
    print('ran', int(sim.liquid.active_count()))
except Exception as e:
    print('raised', type(e).__name__, str(e)[:300].replace(chr(10), ' '))
"""


def _pool_run(tmp_path, deterministic: bool, device: str, mode: str, frames: int):
    cfg = tmp_path / f"pool_{deterministic}_{mode}.yaml"
    cfg.write_text(POOL % ("true" if deterministic else "false", device))
    p = subprocess.run([sys.executable, "-c", _BOUNDS, str(cfg), mode, str(frames)], capture_output=True,
                       text=True, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    lines = {ln.split()[0]: ln.split()[1:] for ln in p.stdout.splitlines() if ln.split()}
    return lines


def test_deterministic_mode_sums_boundary_reactions_in_fixed_point(tmp_path):
    """In deterministic mode the boundary reactions (the liquid's force on floor and pore
    particles) add up in int64 fixed point (dfsph.add_boundary_force: exact in any order, no
    record buffers that dense contact could overflow), and the cloth contact kernels get
    record buffers of CONTACT_RECORDS per thread (solver/determinism.py). Without the mode the
    reactions stay float atomics and nothing is bounded. The slab's reaction after one
    substep (its weight on the floor, mostly) is the same in both to float32 precision. CPU,
    fresh processes (the mode is set before the solver's modules are created)."""
    from wick.solver.determinism import CONTACT_RECORDS

    on = _pool_run(tmp_path, True, "cpu", "bounded", 1)
    assert on["bounds"] == ["0", str(CONTACT_RECORDS), str(CONTACT_RECORDS)], on
    assert on["fixed"] == ["1"] and on["ran"][0] != "0", on
    off = _pool_run(tmp_path, False, "cpu", "bounded", 1)
    assert off["bounds"] == ["0"] * 3 and off["fixed"] == ["0"], off
    r_on = [float(v) for v in on["reaction"]]
    r_off = [float(v) for v in off["reaction"]]
    assert r_off[3] > 0.0 and abs(r_off[1]) > 1e-3  # the slab presses on the floor: a real force
    for a, b in zip(r_on[:3], r_off[:3]):  # (measured: 3e-8 of the total)
        assert abs(a - b) <= 1e-6 * abs(r_off[1]), (r_on, r_off)
    assert abs(r_on[3] - r_off[3]) <= 1e-6 * r_off[3], (r_on, r_off)
