"""Runner checkpoint policy with a stand-in Simulation (fast, exact): SIGTERM -> checkpoint,
exit status resumable, resume is bitwise identical; complete frames are skipped; a damaged
newest checkpoint falls back to the previous one."""

import json
import os
import signal
import warnings

from types import SimpleNamespace

import numpy as np
import pytest

import wick.solver.simulation as simmod
from wick.io import checkpoint as ck
from wick.pipeline.config import load_config
from wick.pipeline.runner import run_shot

SHOT = """
shot: {{name: fake, frame_start: 1, frame_end: 9, substeps: 2, device: cpu}}
liquid: {{particle_radius: 0.02, capacity: 64}}
sources: [{{type: box, lower: [0, 0.1, 0], upper: [0.1, 0.2, 0.1]}}]
output: {{checkpoint_every: {every}, keep_checkpoints: 2, usd: false, vdb: {{enabled: false}}}}
"""


class FakeSim:
    """Chaotic but deterministic float32 dynamics: any state not restored shows up at once."""

    kill_at = None  # send SIGTERM to this process while stepping into this frame index

    def __init__(self, scene, device=None):
        self.scene = scene
        self.time = 0.0
        self.frame_index = 0
        self.x = np.linspace(-1, 1, 48, dtype=np.float32).reshape(16, 3)
        self.injected = 0.0
        self.cloth = object()
        self.primed = 0

    def prime(self):
        self.primed += 1
        self.injected += 1.0

    def advance_frame(self):
        for _ in range(self.scene.substeps):
            self.x = (np.sin(3.7 * self.x + np.float32(self.time)) * np.float32(0.9)).astype(np.float32)
            self.time += self.scene.frame_dt / self.scene.substeps
        self.frame_index += 1
        if FakeSim.kill_at == self.frame_index:
            os.kill(os.getpid(), signal.SIGTERM)

    def step_frame(self):
        self.advance_frame()

    def begin_frame_end(self, state=False):
        """(Simulation.begin_frame_end: the frame's output taken now, handed back by
        finish_frame_end after the next frame may have advanced)."""
        return SimpleNamespace(state=self.frame_state() if state else None, time=self.time,
                               frame_index=self.frame_index, ledger=self.ledger())

    def finish_frame_end(self, end):
        return end.state

    def frame_state(self):
        n = len(self.x)
        return {"time": np.float64(self.time), "liquid_x": self.x.copy(), "liquid_v": np.zeros_like(self.x),
                "liquid_radius": np.full(n, 0.02, np.float32), "liquid_mass": np.ones(n, np.float32),
                "liquid_ids": np.arange(n, dtype=np.int64)}

    def state_dict(self):
        return {"time": np.float64(self.time), "frame_index": np.int64(self.frame_index),
                "liquid.x": self.x.copy(), "coupler.injected": np.float64(self.injected)}

    def load_state_dict(self, d):
        self.time = float(d["time"])
        self.frame_index = int(d["frame_index"])
        self.x = np.array(d["liquid.x"], np.float32)
        self.injected = float(d["coupler.injected"])

    def ledger(self):
        return {"injected": self.injected, "free": float(np.abs(self.x).sum())}


@pytest.fixture
def fake(monkeypatch, tmp_path):
    monkeypatch.setattr(simmod, "Simulation", FakeSim)
    FakeSim.kill_at = None
    yield
    FakeSim.kill_at = None


def _cfg(tmp_path, every=3):
    p = tmp_path / "fake.yaml"
    p.write_text(SHOT.format(every=every))
    return load_config(p)


def _states(out):
    res = {}
    for p in sorted((out / "states").glob("fake.*.npz")):
        with np.load(p) as z:
            res[p.name] = {k: z[k].tobytes() for k in z.files}
    return res


def test_sigterm_checkpoints_and_resume_is_bitwise(fake, tmp_path):
    cfg = _cfg(tmp_path)
    ref = run_shot(cfg, tmp_path / "ref", progress=False, echo=lambda *a: None)
    assert ref.status == "done" and ref.frames_written == list(range(1, 10))
    # checkpoints every 3 frames from frame_start (4, 7) and at the end (9); keep 2
    assert [f for f, _ in ck.list_checkpoints(tmp_path / "ref" / "checkpoints")] == [7, 9]

    FakeSim.kill_at = 4  # SIGTERM while simulating frame 5 (= frame index 4)
    out = tmp_path / "run"
    r1 = run_shot(cfg, out, progress=False, echo=lambda *a: None)
    assert r1.status == "resumable"
    assert r1.frames_written == [1, 2, 3, 4, 5]  # the current frame was finished
    assert r1.checkpoint.name == "checkpoint.0005.npz"
    st = json.loads((out / "status.json").read_text())
    assert st["status"] == "resumable" and st["frame"] == 5
    FakeSim.kill_at = None

    r2 = run_shot(cfg, out, resume=True, progress=False, echo=lambda *a: None)
    assert r2.status == "done" and r2.resumed_from == 5
    assert r2.frames_written == [6, 7, 8, 9]
    assert json.loads((out / "status.json").read_text())["status"] == "complete"
    assert _states(out) == _states(tmp_path / "ref")
    assert (out / "ledger.csv").read_text() == (tmp_path / "ref" / "ledger.csv").read_text()


def test_rerun_skips_complete_frames_unless_force(fake, tmp_path):
    cfg = _cfg(tmp_path)
    out = tmp_path / "run"
    run_shot(cfg, out, progress=False, echo=lambda *a: None)
    before = {p.name: p.stat().st_mtime_ns for p in (out / "states").glob("*.npz")}
    r = run_shot(cfg, out, progress=False, echo=lambda *a: None)
    assert r.frames_written == [] and r.frames_skipped == list(range(1, 10))
    assert {p.name: p.stat().st_mtime_ns for p in (out / "states").glob("*.npz")} == before
    # a missing frame is recomputed from the newest checkpoint before it
    (out / "states" / "fake.0009.npz").unlink()
    r = run_shot(cfg, out, progress=False, echo=lambda *a: None)
    assert r.frames_written == [9] and r.resumed_from == 7
    r = run_shot(cfg, out, force=True, progress=False, echo=lambda *a: None)
    assert r.frames_written == list(range(1, 10)) and r.resumed_from is None


def test_resume_falls_back_past_a_corrupted_checkpoint(fake, tmp_path):
    cfg = _cfg(tmp_path, every=2)
    ref = tmp_path / "ref"
    run_shot(cfg, ref, progress=False, echo=lambda *a: None)
    FakeSim.kill_at = 6  # stop after frame 7: checkpoints 5 (every 2) and 7 (SIGTERM)
    out = tmp_path / "run"
    assert run_shot(cfg, out, progress=False, echo=lambda *a: None).status == "resumable"
    FakeSim.kill_at = None
    newest = ck.checkpoint_path(out / "checkpoints", 7)
    data = newest.read_bytes()
    newest.write_bytes(data[: len(data) - 100])  # truncated
    with pytest.warns(ck.CheckpointWarning, match="checkpoint.0007.npz"):
        r = run_shot(cfg, out, resume=True, progress=False, echo=lambda *a: None)
    assert r.resumed_from == 5 and r.frames_written == [8, 9]  # 6, 7 were complete: not rewritten
    assert _states(out) == _states(ref)


def test_resume_refuses_a_different_simulation(fake, tmp_path):
    from wick.pipeline.config import ConfigError

    cfg = _cfg(tmp_path)
    out = tmp_path / "run"
    run_shot(cfg, out, progress=False, echo=lambda *a: None)
    other = cfg.model_copy(deep=True)
    other.liquid.viscosity = 0.2
    with pytest.raises(ConfigError, match="different config"):
        run_shot(other, out, resume=True, progress=False, echo=lambda *a: None)
