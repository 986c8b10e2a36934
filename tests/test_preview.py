"""Previews: cloth pixels carry the wetness ramp colour, particles are discs of their own
radius, one PNG per state, the contact sheet and the MP4 have the expected sizes / frame
counts, and the plots show the CSV values."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import test_lighting_synth as S  # noqa: E402

pytest.importorskip("matplotlib")
imageio = pytest.importorskip("imageio.v2")

from wick.pipeline import preview as pv  # noqa: E402


def flat_sheet_state(s_value, with_drop=False):
    p = S.cloth_points(1001)
    st = {f"cloth_{S.CLOTH}_points": p, f"cloth_{S.CLOTH}_wetness": np.full(len(p), s_value, np.float32)}
    if with_drop:
        st["liquid_x"] = np.float32([[0.0, S.Y0 + 0.02, 0.0]])
        st["liquid_radius"] = np.float32([0.02])
    counts, idx = S.grid_topology()
    meta = {"shot": S.SHOT, "s_max": S.S_MAX,
            "cloth_topology": {S.CLOTH: {"faceVertexCounts": counts, "faceVertexIndices": idx}}}
    return st, meta


def top_camera():
    # looking straight down at the sheet (centre (0, Y0, 0)), 0.25 m half height, 320x240 px
    return pv.Camera(0.0, 90.0, (0.0, S.Y0, 0.0), 0.125, 320, 240)


@pytest.mark.parametrize("s_value", [0.0, 0.59, S.S_MAX, 1.6])
def test_cloth_pixels_show_the_wetness_ramp(s_value):
    st, meta = flat_sheet_state(s_value)
    img = pv.render_frame(st, meta, top_camera())
    assert img.shape == (240, 320, 3) and img.dtype == np.uint8
    expect = np.asarray(pv.wetness_colormap()(min(s_value / S.S_MAX, 1.0))[:3]) * 255
    # head-on faces: shade 0.35 + 0.65 |n.l| = 1, so the pixel is the ramp colour itself
    assert np.abs(img[120, 160].astype(float) - expect).max() <= 1.0
    # outside the 0.2 m sheet (it spans 160 of the 240 px rows): background
    assert np.abs(img[5, 5].astype(float) - np.asarray(pv.BACKGROUND) * 255).max() <= 1.0


def test_particles_are_discs_of_their_radius():
    st, meta = flat_sheet_state(0.0, with_drop=True)
    img = pv.render_frame(st, meta, top_camera()).astype(float)
    cloth = np.asarray(pv.wetness_colormap()(0.0)[:3]) * 255
    blend = 0.8 * np.asarray(pv.LIQUID) * 255 + 0.2 * cloth  # 80 % opaque over the dry cloth
    assert np.abs(img[120, 160] - blend).max() <= 1.5
    row = np.abs(img[120] - blend).max(1) <= 2.0
    px_per_m = 240 / (2 * 0.125)
    assert abs(row.sum() - 2 * 0.02 * px_per_m) <= 3  # diameter 38.4 px


def test_camera_rotation_is_orthonormal_and_top_view_looks_down():
    for az, el in pv.VIEWS.values():
        R = pv.Camera(az, el).rotation()
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(pv.Camera(0.0, 90.0).light, [0, 1, 0], atol=1e-12)  # from above
    np.testing.assert_allclose(pv.Camera(0.0, 0.0).light, [0, 0, 1], atol=1e-12)


def test_preview_writes_frames_sheet_movie_and_plots(tmp_path):
    S.make_shot(tmp_path, root_cache=False)
    assert pv.main([str(tmp_path), "--quiet", "--size", "320x240"]) == 0
    pdir = tmp_path / "preview"
    pngs = sorted((pdir / "frames").glob("*.png"))
    assert [p.name for p in pngs] == [f"{S.SHOT}.{f:04d}.png" for f in S.FRAMES]
    for p in pngs:
        assert imageio.imread(p).shape[:2] == (240, 320)
    sheet = imageio.imread(pdir / f"{S.SHOT}.contact.png")
    assert sheet.shape[:2] == (120, 3 * 160)  # 3 frames, half size, one row
    np.testing.assert_allclose(sheet[:, 160:320].astype(float),
                               imageio.imread(pngs[1])[:, :, :3].astype(float).reshape(120, 2, 160, 2, 3).mean((1, 3)),
                               atol=0.51)
    r = imageio.get_reader(str(pdir / f"{S.SHOT}.mp4"))
    frames = [f for f in r]
    assert len(frames) == len(S.FRAMES) and frames[0].shape[:2] == (240, 320)
    assert r.get_meta_data()["fps"] == pytest.approx(S.FPS)
    r.close()
    # the first movie frame is the first PNG (lossy codec: small mean error)
    assert np.abs(frames[0].astype(float) - imageio.imread(pngs[0])[:, :, :3]).mean() < 6.0
    assert (pdir / f"{S.SHOT}.ledger.png").is_file() and (pdir / f"{S.SHOT}.timings.png").is_file()


def test_plots_show_the_csv_values(tmp_path):
    S.make_shot(tmp_path, root_cache=False)
    led = pv.plot_ledger(tmp_path / "ledger.csv", tmp_path / "l.png", S.SHOT)
    assert list(led) == ["injected", "free", "absorbed", "in_flight", "killed", "rel_error"]
    np.testing.assert_allclose(led["absorbed"], [0.004, 0.008, 0.012])
    np.testing.assert_allclose(led["injected"], led["free"] + led["absorbed"] + led["in_flight"] + led["killed"])
    tim = pv.plot_timings(tmp_path / "timings.csv", tmp_path / "t.png", S.SHOT)
    assert list(tim) == ["neighbors", "dfsph", "cloth", "porous"]
    np.testing.assert_allclose(tim["dfsph"], [5, 6, 7])
    assert imageio.imread(tmp_path / "t.png").shape[:2] == (400, 800)


def test_preview_bad_input(tmp_path):
    assert pv.main([str(tmp_path)]) == 2  # no states
    S.make_shot(tmp_path, frames=(1001,), root_cache=False)
    assert pv.main([str(tmp_path), "--frames", "1001-1002"]) == 2
    with pytest.raises(SystemExit):
        pv.main([str(tmp_path), "--size", "300x200"])  # not multiples of 16
