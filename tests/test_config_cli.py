"""Shot configs and the CLI: layering, error messages naming file/key/line, exit codes."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from wick.pipeline.cli import main
from wick.pipeline.config import ConfigError, load_config, resolved_yaml

ROOT = Path(__file__).resolve().parents[1]


def write(tmp_path, text, name="shot.yaml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def test_layers_defaults_shot_overrides(tmp_path):
    p = write(tmp_path, """
        shot: {name: layered, fps: 30}
        liquid: {particle_radius: 0.02}
    """)
    cfg = load_config(p, ["liquid.particle_radius=0.03", "shot.substeps=4"])
    assert cfg.shot.fps == 30                       # from the shot file
    assert cfg.shot.frame_start == 1001             # from defaults.yaml
    assert cfg.liquid.particle_radius == 0.03       # override wins
    assert cfg.shot.substeps == 4
    assert cfg.porous.k_p == 16.8 and cfg.porous.s_max == 1.18  # the seed's constants
    again = load_config(p, ["liquid.particle_radius=0.03", "shot.substeps=4"])
    assert resolved_yaml(cfg) == resolved_yaml(again)


@pytest.mark.parametrize("body,key,line", [
    ("liquid:\n  particle_radius: -0.01\n", "liquid.particle_radius", 2),
    ("liquid:\n  particle_radius: abc\n", "liquid.particle_radius", 2),
    ("sources:\n  - type: sphere\n    center: [0, 1, 0]\n", "sources.0.radius", 2),
    ("shot:\n  name: x\n  frobnicate: 3\n", "shot.frobnicate", 3),
    ("colliders:\n  - type: sphere\n    center: [0, 0, 0]\n    radius: -1\n", "colliders.0.radius", 4),
    ("collision:\n  edge_block_dim: 100\n", "collision.edge_block_dim", 2),
    ("cloth_solver:\n  node_block_dim: 32\n", "cloth_solver.node_block_dim", 2),
    ("coupling:\n  cooperative_walks: sometimes\n", "coupling.cooperative_walks", 2),
    ("collision:\n  iterations: 4\n  edge_max_registers: 96\n", "collision.edge_max_registers", 3),
    ("collision:\n  incremental: maybe\n", "collision.incremental", 2),
])
def test_errors_name_file_key_line(tmp_path, body, key, line):
    p = write(tmp_path, body)
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert str(p) in msg and f"'{key}'" in msg and f":{line}" in msg, msg


def test_override_naming_no_field(tmp_path):
    p = write(tmp_path, "shot: {name: x}\n")
    with pytest.raises(ConfigError, match="liquid.viscosityy"):
        load_config(p, ["liquid.viscosityy=0.1"])
    with pytest.raises(ConfigError, match="--set"):
        load_config(p, ["liquid.viscosity=[1,2]"])


def test_yaml_bombs_and_paths_refused(tmp_path):
    bomb = "a: &a [x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{c}: &{c} [*{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}, *{p}]\n"
        for p, c in zip("abcdefgh", "bcdefghi"))
    with pytest.raises(ConfigError, match="alias"):
        load_config(write(tmp_path, bomb, "bomb.yaml"))
    with pytest.raises(ConfigError, match=r"output\.dir|'\.\.'"):
        load_config(write(tmp_path, "output: {dir: ../../etc}\n", "esc.yaml"))
    with pytest.raises(ConfigError, match="absolute"):
        load_config(write(tmp_path, "output: {dir: /tmp/x}\n", "abs.yaml"))
    with pytest.raises(ConfigError, match="too long"):
        load_config(write(tmp_path, "shot: {name: " + "a" * 70000 + "}\n", "big.yaml"))
    with pytest.raises(ConfigError):  # python tags never construct objects
        load_config(write(tmp_path, "shot: !!python/object/apply:os.system ['echo hi']\n", "code.yaml"))


def test_cli_exit_codes_no_traceback(tmp_path, capsys):
    assert main(["validate", str(ROOT / "configs/shots/demo.yaml")]) == 0
    capsys.readouterr()
    assert main(["validate", str(tmp_path / "missing.yaml")]) == 2
    err = capsys.readouterr().err
    assert "missing.yaml" in err and "Traceback" not in err
    unreadable = write(tmp_path, "shot: {name: x}\n", "unreadable.yaml")
    unreadable.write_bytes(b"\xff\xfe\x00garbage")
    assert main(["validate", str(unreadable)]) == 2
    assert "unreadable.yaml" in capsys.readouterr().err
    assert main(["validate", str(ROOT / "configs/shots/demo.yaml"), "--set", "nope.key=1"]) == 2
    assert "nope.key" in capsys.readouterr().err


def test_cli_subprocess_bad_input_exit_2(tmp_path):
    p = write(tmp_path, "liquid:\n  particle_radius: -3\n")
    r = subprocess.run([sys.executable, "-m", "wick.pipeline.cli", "run", str(p), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True)
    assert r.returncode == 2, r.stderr
    assert "liquid.particle_radius" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "o").exists()  # nothing written for bad input


def test_bad_usd_collider_path_exit_2(tmp_path, capsys):
    p = write(tmp_path, """
        shot: {name: x}
        colliders:
          - {type: usd, name: rock, file: nothere.usda, prim: /Rock}
    """)
    assert main(["validate", str(p)]) == 2
    assert "nothere.usda" in capsys.readouterr().err


def test_existing_output_not_overwritten_by_other_config(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "resolved_config.yaml").write_text("shot: {name: other}\n")
    (out / "keep.txt").write_text("precious")
    p = write(tmp_path, """
        shot: {name: tiny, frame_end: 1002, substeps: 2}
        liquid: {particle_radius: 0.05, capacity: 100}
    """)
    assert main(["run", str(p), "--out", str(out), "--device", "cpu", "--quiet"]) == 2
    assert "--force" in capsys.readouterr().err
    assert (out / "keep.txt").read_text() == "precious"
    assert (out / "resolved_config.yaml").read_text() == "shot: {name: other}\n"


def test_grid_edge_pins_name_the_border_rows(tmp_path):
    """pins.edges pins whole border rows/columns of a grid cloth: y0 is the top row of a
    vertical sheet (it hangs from it); a USD cloth refuses corners/edges with the key named."""
    import numpy as np

    from wick.pipeline.scene_builder import build_scene

    p = tmp_path / "s.yaml"
    p.write_text(textwrap.dedent("""
        shot: {name: pins}
        cloths:
          - name: curtain
            grid: {size: [0.4, 0.3], resolution: [5, 4], center: [0, 1, 0], orientation: vertical}
            pins: {edges: [y0], corners: [x0y1]}
    """))
    spec = build_scene(load_config(p)).cloths[0]
    pins = np.asarray(spec.pin_indices)
    v = np.asarray(spec.vertices)
    top = np.flatnonzero(np.isclose(v[:, 1], v[:, 1].max()))
    assert sorted(pins.tolist()) == sorted(set(top.tolist()) | {15})  # the top row + corner x0y1
    assert len(top) == 5 and np.isclose(v[:, 1].max(), 1.15)
    p.write_text(textwrap.dedent("""
        shot: {name: pins}
        cloths:
          - name: towel
            usd: {file: towel.usda, prim: /towel}
            pins: {edges: [y0]}
    """))
    with pytest.raises(ConfigError, match="cloths"):
        load_config(p)


def test_every_switch_of_the_config_reaches_the_solver(tmp_path):
    """Each boolean key of the liquid, coupling, collision, porous and cloth_solver sections that
    the solver's parameters also have (the same name) arrives there, flipped from its default
    by --set: a key the scene builder forgot to pass would be accepted and then ignored (the
    eleventh session's two concurrency switches were, until this test)."""
    import dataclasses

    from wick.pipeline.scene_builder import build_scene

    p = write(tmp_path, """
        shot: {name: switches}
        cloths:
          - name: c
            grid: {size: [0.4, 0.3], resolution: [5, 4], center: [0, 1, 0], orientation: vertical}
    """)
    base = load_config(p)
    pairs = (("liquid", "liquid"), ("coupling", "coupling"), ("collision", "collision"), ("porous", "porous"),
             ("cloth_solver", "cloth"))
    sets, want = [], {}
    for sec, attr in pairs:
        spec_fields = {f.name for f in dataclasses.fields(getattr(build_scene(base), attr))}
        for name, value in getattr(base, sec).model_dump().items():
            if isinstance(value, bool) and name in spec_fields:
                sets.append(f"{sec}.{name}={str(not value).lower()}")
                want[(attr, name)] = not value
    assert len(want) >= 10 and ("liquid", "concurrent_lists") in want and ("coupling", "pore_pair_lists") in want
    spec = build_scene(load_config(p, sets))
    got = {k: getattr(getattr(spec, k[0]), k[1]) for k in want}
    assert got == want, {k: v for k, v in got.items() if v != want[k]}
