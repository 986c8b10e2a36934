"""The demo shot end to end on the CPU: root USD opens with animated points matching the summary."""

import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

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
    first = np.asarray(pts.GetPointsAttr().Get(1001))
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
    # the ledger balances every frame
    import csv

    rows = list(csv.DictReader(open(out / "ledger.csv")))
    assert len(rows) == 48
    for row in rows:
        err_key = "rel_error" if "rel_error" in row else "error"
        assert abs(float(row[err_key])) <= 1e-5
