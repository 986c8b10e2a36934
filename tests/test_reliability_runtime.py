"""Faults at run time on a tiny liquid + cloth shot (CPU): bitwise determinism of a double run,
an injected NaN stopping the run at that frame (stage, frame, last good checkpoint), a full
disk mid-shot (exit 1 naming the path, earlier frames intact), and the health bounds."""

import errno
import json
import textwrap

import numpy as np
import pytest

from wick.pipeline import runner as runner_mod
from wick.pipeline.cli import main
from wick.pipeline.config import load_config
from wick.pipeline.scene_builder import build_scene

SHOT = """
shot: {name: tiny, fps: 24, frame_start: 1, frame_end: 4, substeps: 2, device: cpu}
liquid: {particle_radius: 0.02, capacity: 600}
sources:
  - {type: box, lower: [-0.08, 0.35, -0.08], upper: [0.08, 0.5, 0.08]}
colliders:
  - {type: plane, name: floor, point: [0, 0, 0], normal: [0, 1, 0], size: 1.0}
cloths:
  - name: sheet
    grid: {size: [0.5, 0.5], resolution: [8, 8], center: [0, 0.3, 0]}
    pins: {corners: [x0y0, x1y0, x0y1, x1y1]}
output: {checkpoint_every: 1, keep_checkpoints: 10, usd: false, vdb: {enabled: false}}
"""
SUBSTEPS = 2


@pytest.fixture(scope="module")
def shot(tmp_path_factory):
    d = tmp_path_factory.mktemp("shot")
    p = d / "tiny.yaml"
    p.write_text(textwrap.dedent(SHOT))
    return p


def _states(out, frames=range(1, 5)):
    res = {}
    for f in frames:
        with np.load(out / "states" / f"tiny.{f:04d}.npz") as z:
            res[f] = {k: z[k] for k in z.files}
    return res


@pytest.fixture(scope="module")
def reference(shot, tmp_path_factory):
    """One clean run (frames 1-4)."""
    out = tmp_path_factory.mktemp("ref") / "out"
    assert main(["run", str(shot), "--out", str(out), "--quiet"]) == 0
    return out


# ---------------------------------------------------------------------------------------
def test_double_run_is_bitwise_identical(shot, reference, tmp_path):
    out2 = tmp_path / "again"
    assert main(["run", str(shot), "--out", str(out2), "--quiet"]) == 0
    a, b = _states(reference), _states(out2)
    n_arrays = 0
    for f in a:
        assert a[f].keys() == b[f].keys()
        for k in a[f]:
            assert a[f][k].dtype == b[f][k].dtype and a[f][k].shape == b[f][k].shape, (f, k)
            assert a[f][k].tobytes() == b[f][k].tobytes(), f"frame {f} array {k} differs"
            n_arrays += 1
    # the shot did something: liquid fell, the cloth moved and got wet
    assert n_arrays > 20
    assert a[4]["liquid_x"][:, 1].mean() < a[1]["liquid_x"][:, 1].mean() - 0.01
    assert not np.array_equal(a[4]["cloth_sheet_points"], a[1]["cloth_sheet_points"])
    # the checkpoints (full solver state) agree too
    for f in (2, 3, 4):
        with np.load(reference / "checkpoints" / f"checkpoint.{f:04d}.npz") as za, \
                np.load(out2 / "checkpoints" / f"checkpoint.{f:04d}.npz") as zb:
            assert za.files == zb.files
            for k in za.files:
                if k == "__wick_meta__":  # sidecar metadata holds wall-clock timings
                    continue
                assert za[k].tobytes() == zb[k].tobytes(), (f, k)


# ---------------------------------------------------------------------------------------
def _inject(monkeypatch, cls, method, at_call, poison):
    """Wrap cls.method; after its call number `at_call` (0-based) run poison(self)."""
    orig = getattr(cls, method)
    calls = {"n": 0}

    def wrapped(self, *a, **k):
        r = orig(self, *a, **k)
        if calls["n"] == at_call:
            poison(self)
        calls["n"] += 1
        return r

    monkeypatch.setattr(cls, method, wrapped)


def _nan_vec(arr, index=0):
    v = arr.numpy()
    v[index] = np.nan
    arr.assign(v)


@pytest.mark.parametrize("stage,frame", [("liquid", 3), ("cloth", 2), ("coupling", 4)])
def test_injected_nan_stops_at_that_frame(shot, reference, tmp_path, monkeypatch, capsys, stage, frame):
    from wick.solver.cloth.solver import ClothSolver
    from wick.solver.coupling.coupler import Coupler
    from wick.solver.liquid import LiquidSolver

    # frame f (f > 1) is simulated by step_frame number f - 1; poison its last substep
    at = (frame - 1) * SUBSTEPS - 1
    if stage == "liquid":
        _inject(monkeypatch, LiquidSolver, "step", at, lambda s: _nan_vec(s.v, 5))
    elif stage == "cloth":
        _inject(monkeypatch, ClothSolver, "step", at, lambda s: _nan_vec(s.x, 9))
    else:
        def poison(s):
            m = s.node_mass.numpy()
            m[3] = np.nan
            s.node_mass.assign(m)
        _inject(monkeypatch, Coupler, "porous_step", at, poison)
    out = tmp_path / "out"
    rc = main(["run", str(shot), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 1
    assert "Traceback" not in err
    ck = out / "checkpoints" / f"checkpoint.{frame - 1:04d}.npz"
    line = [x for x in err.splitlines() if "blew up" in x]
    assert line, err
    assert f"at frame {frame} in stage '{stage}'" in line[0], line[0]
    assert "non-finite" in line[0]
    if frame - 1 > 1:  # a checkpoint is written after every frame past the first
        assert f"last good checkpoint: {ck}" in line[0] and ck.exists()
    else:
        assert "last good checkpoint: none" in line[0]
    # earlier frames are written and equal to the clean run; the failed frame is not
    ref = _states(reference, range(1, frame))
    got = _states(out, range(1, frame))
    for f in ref:
        for k in ref[f]:
            assert got[f][k].tobytes() == ref[f][k].tobytes(), (f, k)
    assert not (out / "states" / f"tiny.{frame:04d}.npz").exists()
    status = json.loads((out / "status.json").read_text())
    assert status["status"] == "failed" and status["frame"] == frame and status["stage"] == stage


def test_blowup_resumes_from_the_last_good_checkpoint(shot, reference, tmp_path, monkeypatch, capsys):
    """After a transient blow-up at frame 3, --resume continues from checkpoint 2 and matches."""
    from wick.solver.liquid import LiquidSolver

    out = tmp_path / "out"
    with monkeypatch.context() as mp:
        _inject(mp, LiquidSolver, "step", 2 * SUBSTEPS - 1, lambda s: _nan_vec(s.v, 0))
        assert main(["run", str(shot), "--out", str(out), "--quiet"]) == 1
    capsys.readouterr()
    assert main(["run", str(shot), "--out", str(out), "--quiet", "--resume"]) == 0
    ref, got = _states(reference), _states(out)
    for f in ref:
        for k in ref[f]:
            assert got[f][k].tobytes() == ref[f][k].tobytes(), (f, k)


# ---------------------------------------------------------------------------------------
def test_full_disk_exits_1_naming_the_path_and_keeps_earlier_frames(shot, reference, tmp_path, monkeypatch,
                                                                     capsys):
    orig = runner_mod._write_npz
    fail_frame = 3

    def writer(path, arrays):
        if path.name == f"tiny.{fail_frame:04d}.npz":
            # the disk fills half way through the file: a partial temporary, then ENOSPC
            tmp = path.with_name(path.name + ".partial.tmp")
            tmp.write_bytes(b"PK\x03\x04" + b"\0" * 100)
            raise OSError(errno.ENOSPC, "No space left on device")
        return orig(path, arrays)

    monkeypatch.setattr(runner_mod, "_write_npz", writer)
    out = tmp_path / "out"
    rc = main(["run", str(shot), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 1
    assert "Traceback" not in err
    target = out / "states" / f"tiny.{fail_frame:04d}.npz"
    assert str(target) in err and "No space left on device" in err, err
    assert not target.exists()
    # earlier frames: complete, readable and identical to the clean run
    ref = _states(reference, range(1, fail_frame))
    got = _states(out, range(1, fail_frame))
    for f in ref:
        assert set(got[f]) == set(ref[f])
        for k in ref[f]:
            assert got[f][k].tobytes() == ref[f][k].tobytes(), (f, k)
    status = json.loads((out / "status.json").read_text())
    assert status["status"] == "failed" and str(target) in status["error"]


def test_full_disk_in_checkpoint_names_the_folder(shot, tmp_path, monkeypatch, capsys):
    from wick.pipeline import farm

    def save(self, sim, frame, **meta):
        raise OSError(errno.ENOSPC, "No space left on device", str(self.dir / f"checkpoint.{frame:04d}.npz"))

    monkeypatch.setattr(farm.ShotCheckpoints, "save", save)
    out = tmp_path / "out"
    assert main(["run", str(shot), "--out", str(out), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert str(out / "checkpoints" / "checkpoint.0002.npz") in err and "No space left" in err
    with np.load(out / "states" / "tiny.0002.npz") as z:  # the frame before it is whole
        assert np.isfinite(z["liquid_x"]).all()


# ---------------------------------------------------------------------------------------
def test_health_bounds_on_a_live_simulation(shot):
    """Stretch, speed and density-error bounds, each attributed to its stage."""
    from wick.solver.health import SimulationBlowUp
    from wick.solver.simulation import Simulation

    sim = Simulation(build_scene(load_config(shot)), "cpu")
    sim.prime()
    sim.step_frame()
    m = sim.health.last
    assert m["liquid_nonfinite_x"] == m["cloth_nonfinite_x"] == m["coupling_nonfinite"] == 0
    assert 0.5 < m["cloth_max_stretch"] < 1.5 and 0.0 < m["liquid_max_speed"] < 5.0
    # measured values equal a host recomputation
    x = sim.cloth.x.numpy()
    e = sim.cloth.edge_indices.numpy()
    ratio = np.linalg.norm(x[e[:, 1]] - x[e[:, 0]], axis=1) / (
        sim.cloth.edge_rest.numpy() * np.maximum(sim.cloth.edge_stretch.numpy(), 1.0))
    assert m["cloth_max_stretch"] == pytest.approx(float(ratio.max()), rel=1e-6)
    n = sim.liquid.active_count()
    assert m["liquid_max_speed"] == pytest.approx(float(np.linalg.norm(sim.liquid.v.numpy()[:n], axis=1).max()),
                                                  rel=1e-6)
    # a cloth node dragged 1 m away: stretch far past the bound
    x[10] += np.array([0.0, 1.0, 0.0], np.float32)
    sim.cloth.x.assign(x)
    with pytest.raises(SimulationBlowUp, match=r"stage 'cloth'.*stretched") as e:
        sim.health.check(sim.frame_index)
    assert e.value.stage == "cloth"
    x[10] -= np.array([0.0, 1.0, 0.0], np.float32)
    sim.cloth.x.assign(x)
    sim.health.check(sim.frame_index)  # sane again
    # liquid too fast
    v = sim.liquid.v.numpy()
    v[0] = (2.0e4, 0.0, 0.0)
    sim.liquid.v.assign(v)
    with pytest.raises(SimulationBlowUp, match=r"stage 'liquid'.*speed"):
        sim.health.check(sim.frame_index)
    v[0] = 0.0
    sim.liquid.v.assign(v)
    # density error over the bound (as reported by liquid.stats())
    sim.liquid._stats["density_error"] = 0.5
    with pytest.raises(SimulationBlowUp, match=r"stage 'liquid'.*density error 0.5"):
        sim.health.check(sim.frame_index)
    sim.liquid._stats["density_error"] = float("nan")
    with pytest.raises(SimulationBlowUp, match="density error nan"):
        sim.health.check(sim.frame_index)


def test_frame_checks_read_the_device_in_one_batch(shot):
    """`end_frame_checks` queues its kernels, copies every word it reads in one batch
    (HostStaging.queue) and checks on those copies: no other read of a device array, and the
    same numbers as the checks reading the device one word at a time; a ledger drift and a
    blow-up still raise from the batched path."""
    import warp as wp

    from wick.solver import host_copies
    from wick.solver.health import SimulationBlowUp
    from wick.solver.simulation import Simulation

    sim = Simulation(build_scene(load_config(shot)), "cpu")
    sim.prime()
    sim.advance_frame()
    one_by_one = {"stats": dict(sim.liquid.stats()), "health": dict(sim.health.measure()),
                  "ledger": dict(sim.coupler.ledger())}
    fetches, reads = [], []
    orig_fetch, orig_numpy = host_copies.HostStaging.queue, wp.array.numpy
    inside = [False]

    def fetch(self, arrays):  # (HostStaging.queue: what end_frame_checks' batch goes through)
        fetches.append(sorted(arrays))
        inside[0] = True
        try:
            return orig_fetch(self, arrays)
        finally:
            inside[0] = False

    def numpy(self):
        if not inside[0]:
            reads.append(self.shape)
        return orig_numpy(self)

    host_copies.HostStaging.queue, wp.array.numpy = fetch, numpy
    try:
        sim.end_frame_checks()
    finally:
        host_copies.HostStaging.queue, wp.array.numpy = orig_fetch, orig_numpy
    assert len(fetches) == 1 and reads == []
    assert {"health.flags", "health.fmax", "coupler.ledger", "liquid.speed_max", "liquid.count"} <= set(fetches[0])
    batched = {"stats": sim.liquid.stats(), "health": sim.health.last, "ledger": sim.coupler._last_ledger}
    for key in ("density_error", "divergence_error", "density_iterations", "count", "killed_mass", "max_speed"):
        assert batched["stats"][key] == one_by_one["stats"][key], key
    for key, value in one_by_one["health"].items():
        assert batched["health"][key] == value, key
    for key, value in one_by_one["ledger"].items():
        assert batched["ledger"][key] == value, key
    # the batched path still raises: a ledger drift, then a non-finite cloth node
    m = sim.coupler.node_mass.numpy()
    m[0] += 1.0
    sim.coupler.node_mass.assign(m)
    with pytest.raises(RuntimeError, match="mass ledger drifted"):
        sim.end_frame_checks()
    m[0] -= 1.0
    sim.coupler.node_mass.assign(m)
    sim.end_frame_checks()
    x = sim.cloth.x.numpy()
    x[3, 1] = np.nan
    sim.cloth.x.assign(x)
    with pytest.raises(SimulationBlowUp, match=r"stage 'cloth'.*non-finite"):
        sim.end_frame_checks()
