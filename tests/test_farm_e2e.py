"""End to end on a tiny CPU shot (a few hundred particles, a few frames):

* a two-wedge OpenJD bundle passes `openjd check` and runs with `openjd run`;
* a run killed with SIGKILL mid-shot and resumed gives bitwise identical frame files;
* SIGTERM: checkpoint written, exit 0 with a resumable status, resume completes identically.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
WICK = BIN / "wick"
OPENJD = BIN / "openjd"
DEVICE = os.environ.get("WICK_TEST_DEVICE", "cpu")

# A 0.14 m cube of liquid at r = 0.01 m (7^3 = 343 particles) falling onto a ground plane.
TINY = """
shot:
  name: tiny
  frame_start: 1
  frame_end: {frame_end}
  substeps: 2
  device: {device}
liquid:
  particle_radius: 0.01
  capacity: 600
sources:
  - type: box
    lower: [0.0, 0.05, 0.0]
    upper: [0.14, 0.19, 0.14]
colliders:
  - type: plane
    name: ground
output:
  checkpoint_every: {every}
  keep_checkpoints: 3
  vdb:
    enabled: false
"""


FRAMES = 20


def _shot(tmp_path, frame_end=FRAMES, every=2, name="tiny.yaml"):
    p = tmp_path / name
    p.write_text(TINY.format(frame_end=frame_end, every=every, device=DEVICE))
    return p


def _run(*args, timeout=240, **kw):
    return subprocess.run([str(WICK), *map(str, args)], capture_output=True, text=True, cwd=ROOT,
                          timeout=timeout, **kw)


def _frame_files(out: Path) -> dict:
    """{relative name: {array: bytes}} for states, {name: bytes} for USD frame layers."""
    res = {}
    for p in sorted((out / "states").glob("tiny.*.npz")):
        with np.load(p) as z:
            res[f"states/{p.name}"] = {k: (z[k].dtype.str, z[k].shape, z[k].tobytes()) for k in z.files}
    for p in sorted((out / "usd" / "frames").glob("tiny.*.usd")):
        res[f"usd/{p.name}"] = p.read_bytes()
    return res


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """One uninterrupted run of the shot."""
    d = tmp_path_factory.mktemp("ref")
    shot = _shot(d)
    r = _run("run", shot, "--out", d / "out", "--quiet")
    assert r.returncode == 0, r.stdout + r.stderr
    files = _frame_files(d / "out")
    assert len([k for k in files if k.startswith("states/")]) == FRAMES
    assert len([k for k in files if k.startswith("usd/")]) == FRAMES
    with np.load(d / "out" / "states" / f"tiny.{FRAMES:04d}.npz") as z:
        assert len(z["liquid_x"]) == 343
    return d / "out", files


def _wait_for(path: Path, proc, timeout=180):
    t0 = time.time()
    while not path.exists():
        if proc.poll() is not None:
            raise AssertionError(f"run ended before {path.name} appeared: {proc.returncode}\n"
                                 + proc.stdout.read() + proc.stderr.read())
        if time.time() - t0 > timeout:
            proc.kill()
            raise AssertionError(f"timeout waiting for {path}")
        time.sleep(0.01)


def _assert_same_frames(out, ref_files):
    got = _frame_files(out)
    assert sorted(got) == sorted(ref_files)
    for k in ref_files:
        assert got[k] == ref_files[k], f"{k} differs from the uninterrupted run"


def test_sigkill_then_resume_is_bitwise_identical(tmp_path, reference):
    ref_out, ref_files = reference
    shot = _shot(tmp_path)
    out = tmp_path / "out"
    proc = subprocess.Popen([str(WICK), "run", str(shot), "--out", str(out), "--quiet"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for(out / "checkpoints" / "checkpoint.0005.json", proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    assert not (out / "states" / f"tiny.{FRAMES:04d}.npz").exists(), "the run finished before it was killed"
    assert json.loads((out / "status.json").read_text())["status"] == "running"

    r = _run("run", shot, "--out", out, "--resume", "--quiet")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "resumed" in r.stdout
    assert json.loads((out / "status.json").read_text())["status"] == "complete"
    _assert_same_frames(out, ref_files)
    assert not list(out.rglob(".*.tmp-*")), "temporary files left behind"


def test_sigterm_checkpoints_exits_0_and_resumes(tmp_path, reference):
    ref_out, ref_files = reference
    shot = _shot(tmp_path, every=0)  # periodic checkpoints off: SIGTERM still writes one
    out = tmp_path / "out"
    proc = subprocess.Popen([str(WICK), "run", str(shot), "--out", str(out), "--quiet"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for(out / "states" / "tiny.0003.npz", proc)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stdout + stderr
    status = json.loads((out / "status.json").read_text())
    assert status["status"] == "resumable"
    stopped = status["frame"]
    assert 3 <= stopped < FRAMES
    assert "resumable" in stdout
    ck = out / "checkpoints" / f"checkpoint.{stopped:04d}.npz"
    assert ck.exists() and ck.with_suffix(".json").exists()
    assert not (out / "states" / f"tiny.{stopped + 1:04d}.npz").exists()

    r = _run("run", shot, "--out", out, "--resume", "--quiet")
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"after checkpoint frame {stopped}" in r.stdout
    _assert_same_frames(out, ref_files)
    # ledger continues where it stopped: the same rows as the uninterrupted run
    assert (out / "ledger.csv").read_text() == (ref_out / "ledger.csv").read_text()


def test_two_wedge_bundle_runs_with_openjd(tmp_path):
    shot = _shot(tmp_path, frame_end=4, every=2)
    bundle = tmp_path / "bundle"
    r = _run("farm", "bundle", shot, "-o", bundle, "--wedge", "liquid.viscosity=0.0,0.2", "--chunk", "3")
    assert r.returncode == 0, r.stdout + r.stderr
    c = subprocess.run([str(OPENJD), "check", str(bundle / "template.yaml")], capture_output=True, text=True,
                       timeout=120)
    assert c.returncode == 0, c.stdout + c.stderr
    out = tmp_path / "farm_out"
    env = dict(os.environ, PATH=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}")
    run = subprocess.run([str(OPENJD), "run", str(bundle / "template.yaml"), "--step", "Assemble",
                          "--run-dependencies", "-p", f"file://{bundle / 'openjd_parameters.json'}",
                          "-p", f"WickCommand={WICK}", "-p", f"OutputRoot={out}"],
                         capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)
    log = run.stdout + run.stderr
    assert run.returncode == 0, log[-6000:]
    assert "openjd_progress:" in log
    # 2 Simulate + 2 x ceil(4/3) ExportVolumes + 2 Assemble
    assert "Chunks run: 8" in log or "Tasks run: 8" in log, log[-2000:]
    wedges = json.loads((bundle / "wedges.json").read_text())
    assert wedges == {"0": {"liquid.viscosity": 0.0}, "1": {"liquid.viscosity": 0.2}}
    xs = []
    for i, w in wedges.items():
        d = out / f"wedge_{int(i):04d}"
        cfg = yaml.safe_load((d / "resolved_config.yaml").read_text())
        assert cfg["liquid"]["viscosity"] == w["liquid.viscosity"]
        assert sorted(p.name for p in (d / "states").glob("tiny.*.npz")) == [f"tiny.{f:04d}.npz" for f in range(1, 5)]
        assert sorted(p.name for p in (d / "vdb").glob("tiny.liquid.*.vdb")) == [
            f"tiny.liquid.{f:04d}.vdb" for f in range(1, 5)]
        assert (d / "tiny_lighting.usd").exists() and (d / "tiny.usd").exists()
        assert json.loads((d / "status.json").read_text())["status"] == "complete"
        with np.load(d / "states" / "tiny.0004.npz") as z:
            xs.append(z["liquid_v"].copy())
    # the wedges really differ (viscosity changes the motion), and both started identical
    assert xs[0].shape == xs[1].shape and not np.array_equal(xs[0], xs[1])


WET = """
shot: {{name: wet, frame_start: 1, frame_end: 8, substeps: 2, device: {device}}}
liquid: {{particle_radius: 0.01, capacity: 1000}}
sources:
  - {{type: box, lower: [-0.04, 0.14, -0.04], upper: [0.04, 0.22, 0.04]}}
colliders:
  - {{type: plane, name: ground}}
cloths:
  - name: sheet
    grid: {{size: [0.3, 0.3], resolution: [8, 8], center: [0, 0.1, 0]}}
    pins: {{corners: [x0y0, x1y0, x0y1, x1y1]}}
output: {{checkpoint_every: 3, vdb: {{enabled: false}}}}
"""


def test_resume_with_cloth_and_porous_state_is_bitwise(tmp_path):
    """Cloth nodes, pore particles, saturation and the ledger survive a checkpoint exactly."""
    shot = tmp_path / "wet.yaml"
    shot.write_text(WET.format(device=DEVICE))
    ref, out = tmp_path / "ref", tmp_path / "out"
    assert _run("run", shot, "--out", ref, "--quiet").returncode == 0
    r = _run("run", shot, "--out", out, "--frames", "1-6", "--quiet")  # checkpoints 4 and 6
    assert r.returncode == 0, r.stdout + r.stderr
    (out / "states" / "wet.0006.npz").unlink()  # as if killed while writing frame 6
    r = _run("run", shot, "--out", out, "--resume", "--quiet")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "after checkpoint frame 4" in r.stdout
    names = sorted(p.name for p in (ref / "states").glob("wet.*.npz"))
    assert len(names) == 8
    with np.load(ref / "states" / "wet.0008.npz") as z:
        assert z["cloth_sheet_wetness"].max() > 0  # the liquid reached the cloth: coupling state matters
    for n in names:
        with np.load(ref / "states" / n) as a, np.load(out / "states" / n) as b:
            assert a.files == b.files
            for k in a.files:
                assert a[k].tobytes() == b[k].tobytes(), f"{n}:{k}"
