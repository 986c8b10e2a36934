"""`wick export-volumes`: a copied shot folder gives the same VDB voxels as the original;
`--frames` exports only those frames; bad input exits with code 2."""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import test_lighting_synth as S  # noqa: E402

from wick.io import vdb_out  # noqa: E402
from wick.pipeline import export_volumes as ev  # noqa: E402

pytestmark = pytest.mark.skipif(not vdb_out.have_openvdb(), reason="OpenVDB not installed")


def voxels_of(path):
    grids, meta = vdb_out.read_vdb(path)
    return {name: vdb_out.grid_voxels(g) for name, g in grids.items()}, meta


def test_export_on_a_copied_folder_gives_the_same_voxels(tmp_path):
    a = tmp_path / "run"
    S.make_shot(a)
    assert ev.export_volumes(a)["frames"] == list(S.FRAMES)
    # what a CPU node receives from the farm: the states, the config and the USD cache only
    b = tmp_path / "copy"
    shutil.copytree(a / "states", b / "states")
    shutil.copy(a / "resolved_config.yaml", b)
    shutil.copy(a / f"{S.SHOT}.usd", b)
    assert ev.main([str(b), "--quiet"]) == 0
    for f in S.FRAMES:
        for kind in ("wetness", "liquid"):
            name = f"{S.SHOT}.{kind}.{f:04d}.vdb"
            va, ma = voxels_of(a / "vdb" / name)
            vb, mb = voxels_of(b / "vdb" / name)
            assert sorted(va) == sorted(vb)
            for g in va:
                assert len(va[g][0]) > 0
                np.testing.assert_array_equal(va[g][0], vb[g][0])
                np.testing.assert_array_equal(va[g][1], vb[g][1])
            assert ma == mb
    assert (b / f"{S.SHOT}_lighting.usd").read_text() == (a / f"{S.SHOT}_lighting.usd").read_text()


def test_frames_option_and_config_resolution(tmp_path):
    out = tmp_path / "shot"
    S.make_shot(out)
    assert ev.main([str(out), "--frames", "1002-1003", "--quiet"]) == 0
    assert ev.vdb_frames(out, S.SHOT, "wetness") == [1002, 1003]
    assert ev.vdb_frames(out, S.SHOT, "liquid") == [1002, 1003]
    s = ev.resolve_vdb_settings(out)
    assert (s.voxel_size, s.band_width, s.liquid_voxel) == (S.VOXEL, S.BAND, S.VOXEL)
    s = ev.resolve_vdb_settings(out, {"band_width": 2, "liquid_voxel_size": 0.002})
    assert (s.voxel_size, s.band_width, s.liquid_voxel) == (S.VOXEL, 2.0, 0.002)
    (out / "resolved_config.yaml").unlink()
    s = ev.resolve_vdb_settings(out)
    assert (s.voxel_size, s.band_width) == (0.01, 3.0)  # documented defaults
    g, _ = vdb_out.read_vdb(out / "vdb" / f"{S.SHOT}.wetness.1002.vdb")
    assert g["wetness"].transform.voxelSize()[0] == 0.5  # 0.005 m in cm, exactly


def test_bad_input_exit_codes(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert ev.main([str(empty)]) == 2  # no states
    assert ev.main([str(tmp_path / "nope")]) == 2  # no folder
    out = tmp_path / "shot"
    S.make_shot(out, frames=(1001, 1002))
    assert ev.main([str(out), "--frames", "1001-1005"]) == 2  # frames without states
    assert ev.main([str(out), "--frames", "10x"]) == 2
    assert ev.main([str(out), "--frames", "1002-1001"]) == 2
    assert not (out / "vdb").exists()  # nothing written on bad input
    assert "no state for frames 1003-1005" in capsys.readouterr().err
    assert ev.parse_frames("1001-1003,1007") == [1001, 1002, 1003, 1007]


def test_register_adds_the_subcommand(tmp_path):
    out = tmp_path / "shot"
    S.make_shot(out, frames=(1001,))
    parser = argparse.ArgumentParser(prog="wick")
    sub = parser.add_subparsers(dest="command")
    ev.register(sub)
    args = parser.parse_args(["export-volumes", str(out), "--frames", "1001", "--quiet"])
    assert args.func(args) == 0
    assert (out / "vdb" / f"{S.SHOT}.liquid.1001.vdb").is_file()
    assert ev.have_openvdb() is True
