"""CUDA fast math per module group (solver/build_options.py): what WICK_FAST_MATH selects, and
that the solver's modules carry it (Warp's CPU builds ignore the option)."""

import importlib

import pytest
import warp as wp

from wick.solver import build_options as bo


@pytest.mark.parametrize("value, groups", [
    (None, set(bo.GROUPS)), ("all", set(bo.GROUPS)), ("none", set()), ("off", set()), ("", set()),
    ("sph", {"sph"}), ("SPH, coupling", {"sph", "coupling"}), ("ccd,cloth", {"ccd", "cloth"}),
])
def test_groups_of_the_variable(monkeypatch, value, groups):
    if value is None:
        monkeypatch.delenv("WICK_FAST_MATH", raising=False)
    else:
        monkeypatch.setenv("WICK_FAST_MATH", value)
    assert set(bo.fast_math_groups()) == groups
    for g in bo.GROUPS:
        opts = bo.module_options(g)
        assert opts["enable_backward"] is False
        assert opts.get("fast_math", False) is (g in groups)


def test_unknown_group_names_the_variable(monkeypatch):
    monkeypatch.setenv("WICK_FAST_MATH", "sph,colisions")
    with pytest.raises(ValueError, match="WICK_FAST_MATH.*colisions"):
        bo.fast_math_groups()
    with pytest.raises(ValueError, match="unknown module group"):
        bo.module_options("liquid")


def test_solver_modules_carry_the_setting():
    """Each module group's modules were imported with the setting of this process (the
    default, all groups, unless the variable says otherwise), and keep the extra options."""
    want = bo.fast_math_groups()
    mods = {"sph": ["wick.solver.sph.dfsph_bender2017", "wick.solver.neighbors", "wick.solver.liquid"],
            "coupling": ["wick.solver.coupling.porous_moonkim", "wick.solver.coupling.added_mass"],
            "cloth": ["wick.solver.cloth.pd_wang2015", "wick.solver.cloth.strain_limit_provot1995"],
            "ccd": ["wick.solver.cloth.collisions_bridson2002", "wick.solver.coupling.liquid_cloth_ccd",
                    "wick.solver.cloth.intersections"]}
    for g, names in mods.items():
        for name in names:
            importlib.import_module(name)
            opts = wp.get_module(name).options
            assert opts["fast_math"] is (g in want), name
            assert opts["enable_backward"] is False
    assert wp.get_module("wick.solver.cloth.collisions_bridson2002").options["max_unroll"] == 1


@pytest.mark.parametrize("value, lean", [(None, True), ("0", False), ("off", False), ("1", True), ("on", True)])
def test_lean_launch_of_the_variable(monkeypatch, value, lean):
    if value is None:
        monkeypatch.delenv("WICK_LEAN_LAUNCH", raising=False)
    else:
        monkeypatch.setenv("WICK_LEAN_LAUNCH", value)
    assert bo.lean_launch() is lean
    assert ("default_grid_stride" in bo.module_options("sph")) is lean
    if lean:
        assert bo.module_options("sph")["default_grid_stride"] is False
    monkeypatch.setenv("WICK_LEAN_LAUNCH", "maybe")
    with pytest.raises(ValueError, match="WICK_LEAN_LAUNCH"):
        bo.lean_launch()


def test_the_cli_reports_a_bad_setting_as_bad_input(monkeypatch, capsys):
    from wick.pipeline.cli import EXIT_BAD_INPUT, main

    monkeypatch.setenv("WICK_FAST_MATH", "sph,colisions")
    assert main(["info"]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "WICK_FAST_MATH" in err and "colisions" in err and "Traceback" not in err


_RUN = """
import sys, numpy as np, warp as wp
wp.config.quiet = True
from wick.pipeline.config import load_config
from wick.pipeline.scene_builder import build_scene
from wick.solver.simulation import Simulation
cfg = load_config("configs/shots/demo.yaml", ["shot.substeps=3", "liquid.particle_radius=0.012"])
sim = Simulation(build_scene(cfg), "cpu")
sim.prime()
for _ in range(8):
    sim.step_frame()
st = sim.frame_state()
np.savez(sys.argv[1], **{k: v for k, v in st.items() if isinstance(v, np.ndarray)})
"""


def test_cpu_results_do_not_depend_on_the_setting(tmp_path):
    """Warp's CPU builds ignore fast math and the grid-stride choice: the demo (ball, wet
    hammock, drips) ends bitwise the same with every group fast and with none, although the
    modules are other builds (other hashes)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    import numpy as np

    root = Path(__file__).resolve().parents[1]
    script = tmp_path / "run.py"
    script.write_text(_RUN)
    out = {}
    for tag, env in (("fast", {"WICK_FAST_MATH": "all", "WICK_LEAN_LAUNCH": "1"}),
                     ("exact", {"WICK_FAST_MATH": "none", "WICK_LEAN_LAUNCH": "0"})):
        f = tmp_path / f"{tag}.npz"
        r = subprocess.run([sys.executable, str(script), str(f)], cwd=root, env=dict(os.environ, **env),
                           capture_output=True, text=True)
        assert r.returncode == 0, r.stderr[-2000:]
        out[tag] = np.load(f)
    a, b = out["fast"], out["exact"]
    assert a["liquid_x"].shape[0] > 50  # the liquid is there
    for k in a.files:
        assert np.array_equal(a[k], b[k]), k
