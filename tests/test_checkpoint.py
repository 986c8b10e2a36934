"""Checkpoints: bitwise round trip, atomic writes, corruption detection and fallback, pruning."""

import json
import os
import warnings

import numpy as np
import pytest

from wick.io import checkpoint as ck
from wick.pipeline.atomic import atomic_path, atomic_write_text, temp_name_for


def _state(seed):
    rng = np.random.default_rng(seed)
    return {
        "time": np.float64(0.125 * seed),
        "frame_index": np.int64(seed),
        "liquid.x": rng.standard_normal((64, 3)).astype(np.float32),
        "liquid.count": np.array([37], np.int32),
        "liquid.ids": np.arange(64, dtype=np.int32),
        "coupler.ledger_injected": np.float64(1.0 / 3.0),
        "cloth.x": rng.standard_normal((10, 3)).astype(np.float32),
    }


def _assert_same(a, b):
    assert set(a) == set(b)
    for k in a:
        x, y = np.asarray(a[k]), np.asarray(b[k])
        assert x.dtype == y.dtype, k
        assert x.shape == y.shape, k
        assert x.tobytes() == y.tobytes(), k


def test_round_trip_is_bitwise_and_meta_kept(tmp_path):
    s = _state(3)
    p = ck.write_checkpoint(tmp_path, 3, s, {"config_hash": "abc", "shot": "t"})
    assert p.name == "checkpoint.0003.npz"
    side = json.loads(p.with_suffix(".json").read_text())
    assert side["size"] == p.stat().st_size and len(side["sha256"]) == 64
    frame, s2, meta = ck.load_checkpoint(p)
    assert frame == 3 and meta == {"config_hash": "abc", "shot": "t", "frame": 3}
    _assert_same(s, s2)
    assert isinstance(s2["time"], np.float64) and s2["time"] == 0.375
    # no temporary files left behind
    assert sorted(os.listdir(tmp_path)) == ["checkpoint.0003.json", "checkpoint.0003.npz"]


@pytest.mark.parametrize("damage", ["truncate", "flip", "no_sidecar", "bad_sidecar"])
def test_damaged_newest_falls_back_with_warning_naming_file(tmp_path, damage):
    for f in (10, 20):
        ck.write_checkpoint(tmp_path, f, _state(f), {"config_hash": "h"})
    newest = ck.checkpoint_path(tmp_path, 20)
    data = newest.read_bytes()
    if damage == "truncate":
        newest.write_bytes(data[: len(data) // 2])
    elif damage == "flip":
        b = bytearray(data)
        b[len(b) // 2] ^= 0x01  # one bit inside an array payload: still a valid zip
        newest.write_bytes(bytes(b))
    elif damage == "no_sidecar":
        newest.with_suffix(".json").unlink()
    else:
        newest.with_suffix(".json").write_text("{not json")
    with pytest.warns(ck.CheckpointWarning, match=r"checkpoint\.0020\.npz"):
        got = ck.load_latest_valid(tmp_path)
    assert got is not None
    frame, state, meta = got
    assert frame == 10
    _assert_same(state, _state(10))


def test_verify_detects_single_bit_flip(tmp_path):
    p = ck.write_checkpoint(tmp_path, 1, _state(1), {})
    b = bytearray(p.read_bytes())
    b[-40] ^= 0x80
    p.write_bytes(bytes(b))
    with pytest.raises(ck.CheckpointError, match="corrupted"):
        ck.verify_checkpoint(p)


def test_all_invalid_or_empty_returns_none(tmp_path):
    assert ck.load_latest_valid(tmp_path / "missing") is None
    p = ck.write_checkpoint(tmp_path, 5, _state(5), {})
    p.write_bytes(b"PK\x03\x04garbage")
    with pytest.warns(ck.CheckpointWarning):
        assert ck.load_latest_valid(tmp_path) is None


def test_config_hash_mismatch_is_skipped(tmp_path):
    ck.write_checkpoint(tmp_path, 2, _state(2), {"config_hash": ck.config_hash({"a": 1})})
    ck.write_checkpoint(tmp_path, 4, _state(4), {"config_hash": ck.config_hash({"a": 2})})
    with pytest.warns(ck.CheckpointWarning, match="checkpoint.0004.npz"):
        frame, _, _ = ck.load_latest_valid(tmp_path, config_hash=ck.config_hash({"a": 1}))
    assert frame == 2


def test_config_hash_canonical_and_exclude():
    a = {"sim": {"dt": 0.1, "n": 3}, "output": {"dir": "/a", "every": 2}}
    b = {"output": {"every": 2, "dir": "/b"}, "sim": {"n": 3, "dt": 0.1}}
    assert ck.config_hash(a) != ck.config_hash(b)
    assert ck.config_hash(a, exclude=["output.dir"]) == ck.config_hash(b, exclude=["output.dir"])
    assert ck.config_hash({"t": (1, 2)}) == ck.config_hash({"t": [1, 2]})


def test_keep_last_k(tmp_path):
    for f in range(0, 60, 10):
        ck.write_checkpoint(tmp_path, f, _state(f), {}, keep=3)
    assert [f for f, _ in ck.list_checkpoints(tmp_path)] == [30, 40, 50]
    assert sorted(p.name for p in tmp_path.glob("*.json")) == [
        "checkpoint.0030.json", "checkpoint.0040.json", "checkpoint.0050.json"]


def test_object_arrays_refused(tmp_path):
    with pytest.raises(TypeError, match="bad"):
        ck.write_checkpoint(tmp_path, 0, {"bad": np.array([{}], dtype=object)}, {})
    assert ck.list_checkpoints(tmp_path) == []


# ---------------------------------------------------------------------------- atomic helpers
def test_atomic_failure_leaves_previous_file(tmp_path):
    target = tmp_path / "frame.0001.usd"
    atomic_write_text(target, "complete v1")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            assert tmp.parent == tmp_path and tmp.name.startswith(".") and tmp.suffix == ".usd"
            tmp.write_text("half")
            raise RuntimeError("killed")
    assert target.read_text() == "complete v1"
    assert os.listdir(tmp_path) == ["frame.0001.usd"]


def test_atomic_path_works_with_numpy_savez(tmp_path):
    target = tmp_path / "states" / "s.0002.npz"
    with atomic_path(target) as tmp:
        np.savez(tmp, a=np.arange(4))
    assert temp_name_for(target).name == f".s.0002.tmp-{os.getpid()}.npz"
    assert os.listdir(target.parent) == ["s.0002.npz"]
    with np.load(target) as z:
        assert z["a"].tolist() == [0, 1, 2, 3]


def test_stale_temporaries_of_dead_processes_are_removed(tmp_path):
    from wick.pipeline.atomic import remove_stale_temps

    dead = subprocess_dead_pid()
    (tmp_path / "states").mkdir()
    stale = tmp_path / "states" / f".s.0003.tmp-{dead}.npz"
    stale.write_bytes(b"half")
    live = tmp_path / f".x.tmp-{os.getpid()}.usd"
    live.write_bytes(b"mine")
    keep = tmp_path / "states" / "s.0003.npz"
    keep.write_bytes(b"whole")
    assert remove_stale_temps(tmp_path) == [stale]
    assert live.exists() and keep.exists() and not stale.exists()


def subprocess_dead_pid():
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid
