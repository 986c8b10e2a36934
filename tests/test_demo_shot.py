"""The demo shot end to end on the CPU: root USD opens with animated points matching the summary."""

import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_demo_shot_end_to_end_cpu(tmp_path):
    out = tmp_path / "demo"
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "wick.pipeline.cli", "run", str(ROOT / "configs/shots/demo.yaml"),
                        "--device", "cpu", "--out", str(out), "--quiet", "--set", "output.vdb.enabled=false"],
                       capture_output=True, text=True, timeout=600)
    wall = time.perf_counter() - t0
    assert r.returncode == 0, r.stderr[-3000:]
    assert wall < 180.0, f"demo took {wall:.0f} s on the CPU (limit 180 s)"
    m = re.search(r"particles\s+(\d+)", r.stdout)
    assert m, r.stdout
    n_summary = int(m.group(1))
    frames = re.search(r"frames\s+(\d+) \((\d+)-(\d+)\)", r.stdout)
    assert frames and frames.group(2) == "1001" and frames.group(3) == "1048"

    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(out / "demo.usd"))
    assert stage.GetStartTimeCode() == 1001 and stage.GetEndTimeCode() == 1048
    assert UsdGeom.GetStageUpAxis(stage) == "Y" and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetFramesPerSecond() == 24 and stage.GetTimeCodesPerSecond() == 24
    assert stage.GetDefaultPrim().GetPath() == "/World"
    pts = UsdGeom.Points(stage.GetPrimAtPath("/World/Liquid"))
    first = np.asarray(pts.GetPointsAttr().Get(1010))  # the ball appears at t = 0.25 s (frame 1007)
    last = np.asarray(pts.GetPointsAttr().Get(1048))
    assert len(last) == n_summary
    assert len(first) > 0 and not np.array_equal(first[: len(last)], last[: len(first)])  # animated
    ids = pts.GetIdsAttr().Get(1048)
    assert len(ids) == len(last) == len(pts.GetWidthsAttr().Get(1048))
    cloth = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Cloth/hammock"))
    p0, p1 = np.asarray(cloth.GetPointsAttr().Get(1001)), np.asarray(cloth.GetPointsAttr().Get(1048))
    assert p0.shape == p1.shape == (625, 3) and np.abs(p1 - p0).max() > 1e-3
    wet = np.asarray(cloth.GetPrimvarsAPI().GetPrimvar("wetness").Get(1048)) if hasattr(cloth, "GetPrimvarsAPI") \
        else np.asarray(UsdGeom.PrimvarsAPI(cloth.GetPrim()).GetPrimvar("wetness").Get(1048))
    assert wet.max() > 0.0  # the demo shows absorption
    _demo_acceptance(out)
    # the ledger balances every frame
    import csv

    rows = list(csv.DictReader(open(out / "ledger.csv")))
    assert len(rows) == 48
    for row in rows:
        err_key = "rel_error" if "rel_error" in row else "error"
        assert abs(float(row[err_key])) <= 1e-5
    # ... and ledger.csv holds the ledger each frame's state carries (the same read)
    for row in rows:
        with np.load(out / "states" / f"demo.{int(row['frame']):04d}.npz") as z:
            for k in ("injected", "free", "in_flight", "absorbed", "killed"):
                assert float(row[k]) == pytest.approx(float(z["ledger_" + k]), rel=1e-8, abs=1e-15), (row["frame"], k)


def _demo_acceptance(out):
    """Issue 4 acceptance on the demo's frame states: the 54 g hammock catches the 2.1 kg ball
    without the coupling blowing up, soaks it up, the wet patch spreads and drips fall."""
    import yaml

    states = sorted((out / "states").glob("demo.*.npz"))
    assert len(states) == 48
    frames = [dict(np.load(p)) for p in states]
    lim = yaml.safe_load(open(out / "resolved_config.yaml"))["cloths"][0]["material"]["stretch_limit"]
    born = next(i for i, z in enumerate(frames) if len(z["liquid_x"]))
    top0 = float(frames[born]["liquid_x"][:, 1].max())
    p0 = frames[0]["cloth_hammock_points"]
    g = p0.reshape(25, 25, 3)

    def edges(q):
        q = q.reshape(25, 25, 3)
        return np.concatenate([np.linalg.norm(q[1:] - q[:-1], axis=2).ravel(),
                               np.linalg.norm(q[:, 1:] - q[:, :-1], axis=2).ravel()])

    l0 = edges(g)
    # no spray above the ball: the bulk stays below where it started; a lone splash droplet may
    # leave the impact at up to ~1.3x the impact speed (ymax <= top0 + 0.25 m: a 0.39 m drop),
    # as one in ~500 does here (its height changes by 20 cm with float rounding of the
    # coupling's sums: the old, exact "max <= top0 + 5 cm" passed or failed on 1e-7 changes);
    # a coupling blow-up throws many particles at many times the impact speed
    live = [z["liquid_x"][:, 1] for z in frames[born:] if len(z["liquid_x"])]
    ymax = max(float(y.max()) for y in live)
    assert ymax <= top0 + 0.25, (ymax, top0)
    assert max(float(np.percentile(y, 99)) for y in live) <= top0 + 0.05
    assert max(int((y > top0 + 0.05).sum()) for y in live) <= 2
    stretch = max(float((edges(z["cloth_hammock_points"]) / l0).max()) for z in frames)
    assert stretch <= 1.15 * lim, stretch
    last = frames[-1]
    injected = float(last["ledger_injected"])
    assert float(last["ledger_killed"]) < 0.05 * injected  # caught, not sprayed out of the domain
    assert float(last["ledger_absorbed"]) > 0.25 * injected  # soaked up
    wet = [int((z["cloth_hammock_wetness"] > 0.05).sum()) for z in frames]
    contact = next(i for i, w in enumerate(wet) if w > 0)
    assert max(float(z["cloth_hammock_wetness"].max()) for z in frames) > 0.95  # saturated under the ball
    assert wet[-1] > 2 * wet[contact + 2]  # the wet patch spreads
    assert max(float(z["ledger_in_flight"]) for z in frames) > 0.0  # drips
