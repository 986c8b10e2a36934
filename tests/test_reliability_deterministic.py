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
    )
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "floor False 0" in p.stdout and "floor True 48" in p.stdout
    assert "module 1 48" in p.stdout, p.stdout  # (RUN_TO_RUN = 1)
