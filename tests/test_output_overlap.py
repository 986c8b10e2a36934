"""Overlapped output (`output.overlap`, issue 7): a frame's USD layer and state file are
written on a writer thread while the next frame simulates. The files are bitwise those of
writing in turn, the writes really run beside the simulation, and a write error still stops
the shot at that frame with the earlier frames whole."""

import errno
import os
import textwrap
import threading

import numpy as np
import pytest

from wick.pipeline import runner as runner_mod
from wick.pipeline.cli import main

SHOT = """
shot: {name: ov, fps: 24, frame_start: 1, frame_end: 5, substeps: 2, device: cpu}
liquid: {particle_radius: 0.02, capacity: 600}
sources:
  - {type: box, lower: [-0.08, 0.35, -0.08], upper: [0.08, 0.5, 0.08]}
colliders:
  - {type: plane, name: floor, point: [0, 0, 0], normal: [0, 1, 0], size: 1.0}
cloths:
  - name: sheet
    grid: {size: [0.5, 0.5], resolution: [8, 8], center: [0, 0.3, 0]}
    pins: {corners: [x0y0, x1y0, x0y1, x1y1]}
output: {checkpoint_every: 2, usd: true, vdb: {enabled: false}}
"""


@pytest.fixture(scope="module")
def shot(tmp_path_factory):
    p = tmp_path_factory.mktemp("ov") / "ov.yaml"
    p.write_text(textwrap.dedent(SHOT))
    return p


def _files(out):
    return {p.relative_to(out).as_posix(): p.read_bytes()
            for p in sorted(out.rglob("*")) if p.is_file() and (p.suffix in (".npz", ".usd", ".usda"))
            and "checkpoints" not in p.parts}


def _assert_same_files(a, b, fa, fb):
    """The files of output folders a and b (`_files`) are bitwise the same: each .npz array by
    array, the rest byte for byte."""
    for k in fa:
        if k.endswith(".npz"):
            with np.load(a / k) as za, np.load(b / k) as zb:
                assert za.files == zb.files
                for n in za.files:
                    assert za[n].tobytes() == zb[n].tobytes(), (k, n)
        else:
            assert fa[k] == fb[k], k


def test_overlapped_output_is_bitwise_the_output_in_turn(shot, tmp_path):
    a, b = tmp_path / "overlap", tmp_path / "in_turn"
    assert main(["run", str(shot), "--out", str(a), "--quiet"]) == 0
    assert main(["run", str(shot), "--out", str(b), "--quiet", "--set", "output.overlap=false"]) == 0
    fa, fb = _files(a), _files(b)
    frames = [k for k in fa if k.startswith("usd/frames/")]
    assert len(frames) == 5 and len([k for k in fa if k.startswith("states/")]) == 5
    assert fa.keys() == fb.keys()
    _assert_same_files(a, b, fa, fb)
    rows = (a / "timings.csv").read_text().splitlines()
    assert len(rows) == 6 and all(float(r.split(",")[2]) > 0.0 for r in rows[1:])  # output_ms measured


def test_the_write_of_a_frame_runs_while_the_next_frame_simulates(shot, tmp_path, monkeypatch):
    """Frame 2's state file is held back until frame 3 has started to simulate (frame 2 has no
    checkpoint, which would wait for it: checkpoints follow frames 3 and 5). Written in turn,
    frame 3 could not start while the write waits, and the wait would time out."""
    import time

    from wick.solver.simulation import Simulation

    orig_write, orig_step, orig_submit = runner_mod._write_npz, Simulation.advance_frame, runner_mod._FrameOutput.submit
    steps = []
    at_submit = {}
    seen = {}

    def step(self):
        steps.append(1)
        return orig_step(self)

    def submit(self, frame, state, row):
        at_submit[frame] = len(steps)  # frames stepped when this frame was handed over
        return orig_submit(self, frame, state, row)

    def write(path, arrays):
        if path.name == "ov.0002.npz":
            n = at_submit[2]
            t = time.monotonic()
            while len(steps) == n and time.monotonic() - t < 60.0:
                time.sleep(0.01)
            seen["overlap"] = len(steps) > n
            seen["thread"] = threading.current_thread().name
        return orig_write(path, arrays)

    monkeypatch.setattr(Simulation, "advance_frame", step)
    monkeypatch.setattr(runner_mod._FrameOutput, "submit", submit)
    monkeypatch.setattr(runner_mod, "_write_npz", write)
    # (frames in turn: pipelined, frame 3 would be simulated before frame 2 is handed over)
    assert main(["run", str(shot), "--out", str(tmp_path / "o"), "--quiet",
                 "--set", "shot.pipelined_frames=false"]) == 0
    assert seen["thread"].startswith("wick-output")
    assert seen["overlap"], "frame 3 did not start while frame 2 was being written"


def test_pipelined_frames_check_each_frame_while_the_next_simulates_and_write_the_same_files(shot, tmp_path,
                                                                                           monkeypatch):
    """shot.pipelined_frames (the default): frame N + 1's substeps are queued before frame N's
    checks and output copies are read (`Simulation.begin_frame_end` / `finish_frame_end`),
    except before a checkpoint frame (3 and 5 here) and the last; the files, the ledger and the
    checkpoints are bitwise those of the frames in turn."""
    from wick.solver.simulation import Simulation

    orig_adv, orig_fin = Simulation.advance_frame, Simulation.finish_frame_end
    log = []

    def adv(self):
        orig_adv(self)
        log.append(("advance", self.frame_index))

    def fin(self, end):
        log.append(("finish", end.frame_index, self.frame_index))
        return orig_fin(self, end)

    a, b = tmp_path / "pipelined", tmp_path / "in_turn"
    monkeypatch.setattr(Simulation, "advance_frame", adv)
    monkeypatch.setattr(Simulation, "finish_frame_end", fin)
    assert main(["run", str(shot), "--out", str(a), "--quiet"]) == 0
    piped = list(log)
    log.clear()
    assert main(["run", str(shot), "--out", str(b), "--quiet", "--set", "shot.pipelined_frames=false"]) == 0
    serial = list(log)
    # frames 2..5 are frame indices 1..4; checkpoints follow frames 3 (index 2) and 5 (index 4)
    ahead = {f[1]: f[2] - f[1] for f in piped if f[0] == "finish"}
    assert ahead == {1: 1, 2: 0, 3: 1, 4: 0}, piped
    assert all(f[2] == f[1] for f in serial if f[0] == "finish")
    fa, fb = _files(a), _files(b)
    assert len([k for k in fa if k.startswith("states/")]) == 5 and fa.keys() == fb.keys()
    _assert_same_files(a, b, fa, fb)
    assert (a / "ledger.csv").read_text() == (b / "ledger.csv").read_text()
    for ck in sorted((a / "checkpoints").glob("*.npz")):
        with np.load(ck) as za, np.load(b / "checkpoints" / ck.name) as zb:
            assert za.files == zb.files
            for n in za.files:
                if n != "__wick_meta__":  # (the config's hash and the timings differ)
                    assert za[n].tobytes() == zb[n].tobytes(), (ck.name, n)


def test_a_full_disk_with_overlap_stops_at_that_frame_and_keeps_the_earlier_ones(shot, tmp_path, monkeypatch,
                                                                                  capsys):
    orig = runner_mod._write_npz

    def write(path, arrays):
        if path.name == "ov.0003.npz":
            raise OSError(errno.ENOSPC, "No space left on device")
        return orig(path, arrays)

    monkeypatch.setattr(runner_mod, "_write_npz", write)
    out = tmp_path / "o"
    rc = main(["run", str(shot), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 1 and "Traceback" not in err
    target = out / "states" / "ov.0003.npz"
    assert str(target) in err and "No space left on device" in err
    assert not target.exists()
    for f in (1, 2):
        with np.load(out / "states" / f"ov.{f:04d}.npz") as z:
            assert len(z["liquid_x"]) > 0 or f == 1
    assert not (out / "states" / "ov.0004.npz").exists()  # nothing is written after the failed frame


@pytest.mark.skipif(not os.environ.get("WICK_TEST_DEVICE", "cpu").startswith("cuda"),
                    reason="needs a CUDA device (WICK_TEST_DEVICE=cuda:0)")
def test_pipelined_frames_on_a_gpu_write_each_frame_its_own_state(shot, tmp_path):
    """On a GPU the pipelined frames wait for a frame's copies through a CUDA event while the
    next frame is queued: each written frame must still be that frame's state, not the next
    one's. The GPU's atomics make two runs differ by rounding only, far less than a frame's
    motion, which a frame's offset would show."""
    dev = os.environ["WICK_TEST_DEVICE"]
    a, b = tmp_path / "pipelined", tmp_path / "in_turn"
    common = ["--quiet", "--set", f"shot.device={dev}", "--set", "output.usd=false"]  # (states only)
    assert main(["run", str(shot), "--out", str(a)] + common) == 0
    assert main(["run", str(shot), "--out", str(b)] + common + ["--set", "shot.pipelined_frames=false"]) == 0
    moved = []

    def by_id(z):
        return dict(zip(z["liquid_ids"].tolist(), z["liquid_x"]))

    for f in range(2, 6):
        with np.load(a / "states" / f"ov.{f:04d}.npz") as za, np.load(b / "states" / f"ov.{f:04d}.npz") as zb, \
                np.load(b / "states" / f"ov.{f - 1:04d}.npz") as zp:
            xa, xb, xp = by_id(za), by_id(zb), by_id(zp)
        common = xa.keys() & xb.keys()  # (absorption may remove a particle in one run only)
        assert len(common) >= 0.95 * max(len(xa), len(xb)) > 0, f
        assert max(float(np.abs(xa[i] - xb[i]).max()) for i in common) < 1e-3, f
        moved.append(max(float(np.abs(xb[i] - xp[i]).max()) for i in xb.keys() & xp.keys()))
    assert max(moved) > 1e-2  # a frame's offset would have shown
