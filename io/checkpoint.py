"""Solver checkpoints: the full ``Simulation.state_dict()`` on disk, atomically, with a checksum.

Layout of a checkpoint folder (``<out>/checkpoints/``)::

    checkpoint.0010.npz     every array of the state dict (``numpy.savez``, no pickles),
                            plus ``__wick_meta__`` (the meta dict as UTF-8 JSON, uint8)
    checkpoint.0010.json    sidecar: {"format", "frame", "file", "size", "sha256", "meta"}

``frame`` is the number of frames *completed* when the state was taken (the state continues
with frame ``frame + 1`` of the shot, in the runner's numbering). The npz is written first,
the sidecar last, both through :mod:`wick.io.atomic` (temporary name, fsync, rename),
so a checkpoint is *valid* only once its sidecar exists and the npz matches the sidecar's
size and SHA-256 and loads completely. A process killed between the two writes leaves an
npz without a sidecar: it is ignored (with a warning) and the previous checkpoint is used.

``meta`` should carry at least ``config_hash`` (see :func:`config_hash`) so that a resume
with a different simulation config can be refused by the caller.

This module imports only numpy and the standard library (plus the atomic helpers); it is
in ``io/`` because it is file I/O, and it knows nothing about the solver beyond "a flat dict
of numpy arrays and scalars".
"""

from __future__ import annotations

import hashlib
import io as _pyio
import json
import logging
import os
import re
import warnings
from pathlib import Path
from typing import Any, Iterable, Optional, Union

import numpy as np

from wick.io.atomic import atomic_write_bytes

__all__ = [
    "CheckpointError",
    "CheckpointWarning",
    "FORMAT",
    "checkpoint_path",
    "config_hash",
    "list_checkpoints",
    "load_checkpoint",
    "load_latest_valid",
    "prune_checkpoints",
    "verify_checkpoint",
    "write_checkpoint",
]

log = logging.getLogger(__name__)

FORMAT = "wick-checkpoint-1"
"""Value of the sidecar's ``format`` key."""

_META_KEY = "__wick_meta__"
_NAME_RE = re.compile(r"^checkpoint\.(\d+)\.npz$")

PathLike = Union[str, os.PathLike]


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, truncated, corrupted or of an unknown format."""


class CheckpointWarning(UserWarning):
    """A checkpoint was skipped (invalid) and an older one is used instead."""


# --------------------------------------------------------------------------------------
def checkpoint_path(ckpt_dir: PathLike, frame: int) -> Path:
    """``<ckpt_dir>/checkpoint.<FFFF>.npz`` (frame zero-padded to 4 digits, more if needed)."""
    return Path(ckpt_dir) / f"checkpoint.{int(frame):04d}.npz"


def _sidecar(npz: Path) -> Path:
    return npz.with_suffix(".json")


def _canonical(obj: Any, sort: bool = True) -> Any:
    """JSON-able form (tuples as lists, numpy as python; dict keys sorted if ``sort``)."""
    if isinstance(obj, dict):
        keys = sorted(obj, key=str) if sort else list(obj)
        return {str(k): _canonical(obj[k], sort) for k in keys}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v, sort) for v in obj]
    if isinstance(obj, np.ndarray):
        return _canonical(obj.tolist(), sort)
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "model_dump"):  # pydantic models
        return _canonical(obj.model_dump(mode="json"), sort)
    return obj


def config_hash(config: Any, exclude: Iterable[str] = ()) -> str:
    """SHA-256 (hex) of a config's canonical JSON.

    ``config`` is a dict or a pydantic model. ``exclude`` lists top-level or dotted keys
    (``"output.dir"``) to leave out, e.g. fields that do not change the simulation (output
    paths, the last frame) so that extending a shot can still resume.
    """
    data = _canonical(config)
    for key in exclude:
        parts = key.split(".")
        d = data
        for p in parts[:-1]:
            d = d.get(p) if isinstance(d, dict) else None
            if d is None:
                break
        if isinstance(d, dict):
            d.pop(parts[-1], None)
    blob = json.dumps(data, sort_keys=True, separators=(",", ":"), default=str).encode()
    return hashlib.sha256(blob).hexdigest()


# --------------------------------------------------------------------------------------
def _encode_state(state: dict, meta: dict) -> bytes:
    arrays = {}
    for k, v in state.items():
        if k == _META_KEY:
            raise ValueError(f"state key {_META_KEY!r} is reserved")
        a = np.asarray(v)
        if a.dtype == object:
            raise TypeError(f"checkpoint state {k!r} has dtype object (not storable without pickle)")
        arrays[k] = a
    arrays[_META_KEY] = np.frombuffer(json.dumps(_canonical(meta, sort=False)).encode(), dtype=np.uint8)
    buf = _pyio.BytesIO()
    np.savez(buf, **arrays)  # uncompressed: fast, and bitwise round trip
    return buf.getvalue()


def write_checkpoint(ckpt_dir: PathLike, frame: int, state: dict, meta: Optional[dict] = None,
                     keep: Optional[int] = None) -> Path:
    """Write ``state`` (flat dict name -> numpy array/scalar) as checkpoint ``frame``.

    Atomic: the npz and then its sidecar json (size + SHA-256 + meta) are each written to a
    temporary sibling, fsynced and renamed. ``meta`` is stored in both files; ``frame`` is
    added to it. If ``keep`` is a positive int, older checkpoints beyond the newest ``keep``
    are deleted afterwards. Returns the npz path.
    """
    ckpt_dir = Path(ckpt_dir)
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    meta = dict(meta or {})
    meta["frame"] = int(frame)
    data = _encode_state(state, meta)
    path = checkpoint_path(ckpt_dir, frame)
    # A stale sidecar of an older checkpoint of the same frame must not validate the new npz
    # in the window between the two renames.
    side = _sidecar(path)
    if side.exists():
        side.unlink()
    atomic_write_bytes(path, data)
    sidecar = {
        "format": FORMAT,
        "frame": int(frame),
        "file": path.name,
        "size": len(data),
        "sha256": hashlib.sha256(data).hexdigest(),
        "meta": _canonical(meta, sort=False),
    }
    atomic_write_bytes(side, (json.dumps(sidecar, indent=2) + "\n").encode())
    if keep is not None and keep > 0:
        prune_checkpoints(ckpt_dir, keep)
    return path


def list_checkpoints(ckpt_dir: PathLike) -> list[tuple[int, Path]]:
    """All ``checkpoint.<FFFF>.npz`` files (valid or not), sorted by frame, oldest first."""
    ckpt_dir = Path(ckpt_dir)
    if not ckpt_dir.is_dir():
        return []
    out = []
    for p in ckpt_dir.iterdir():
        m = _NAME_RE.match(p.name)
        if m and p.is_file():
            out.append((int(m.group(1)), p))
    out.sort()
    return out


def verify_checkpoint(path: PathLike) -> dict:
    """Check the npz against its sidecar; return the sidecar dict or raise CheckpointError."""
    path = Path(path)
    side = _sidecar(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    if not side.is_file():
        raise CheckpointError(f"checkpoint {path} has no sidecar {side.name} (incomplete write)")
    try:
        info = json.loads(side.read_text())
    except (OSError, ValueError) as e:
        raise CheckpointError(f"checkpoint sidecar {side} is unreadable: {e}") from e
    if not isinstance(info, dict) or info.get("format") != FORMAT:
        raise CheckpointError(f"checkpoint sidecar {side} has an unknown format")
    data = path.read_bytes()
    if len(data) != info.get("size"):
        raise CheckpointError(
            f"checkpoint {path} is truncated or padded: {len(data)} bytes, expected {info.get('size')}")
    digest = hashlib.sha256(data).hexdigest()
    if digest != info.get("sha256"):
        raise CheckpointError(f"checkpoint {path} is corrupted: SHA-256 {digest} != {info.get('sha256')}")
    return info


def load_checkpoint(path: PathLike, verify: bool = True) -> tuple[int, dict, dict]:
    """Load one checkpoint: ``(frame, state, meta)``; raises CheckpointError if invalid.

    0-d arrays come back as numpy scalars of the stored dtype (``np.float64`` etc.), other
    arrays with their stored dtype and shape: the round trip is bitwise.
    """
    path = Path(path)
    if verify:
        verify_checkpoint(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            state = {}
            meta = {}
            for k in z.files:
                a = z[k]
                if k == _META_KEY:
                    meta = json.loads(a.tobytes().decode())
                else:
                    state[k] = a[()] if a.ndim == 0 else a
    except CheckpointError:
        raise
    except Exception as e:  # zipfile.BadZipFile, ValueError, OSError, EOFError...
        raise CheckpointError(f"checkpoint {path} cannot be read: {e}") from e
    m = _NAME_RE.match(path.name)
    frame = int(meta.get("frame", int(m.group(1)) if m else -1))
    return frame, state, meta


def load_latest_valid(ckpt_dir: PathLike, config_hash: Optional[str] = None,
                      max_frame: Optional[int] = None) -> Optional[tuple[int, dict, dict]]:
    """Newest checkpoint that verifies and loads: ``(frame, state, meta)``, or None.

    A truncated, corrupted or incomplete newer checkpoint is skipped with a
    :class:`CheckpointWarning` (and a log line) naming the file, and the previous one is
    tried. If ``config_hash`` is given, checkpoints whose ``meta["config_hash"]`` differs are
    skipped the same way (they belong to another config). Checkpoints of frames above
    ``max_frame`` are not considered (silently).
    """
    for frame, path in reversed(list_checkpoints(ckpt_dir)):
        if max_frame is not None and frame > max_frame:
            continue
        try:
            f, state, meta = load_checkpoint(path)
        except CheckpointError as e:
            msg = f"skipping invalid checkpoint {path}: {e}"
            log.warning(msg)
            warnings.warn(msg, CheckpointWarning, stacklevel=2)
            continue
        if config_hash is not None and meta.get("config_hash") != config_hash:
            msg = (f"skipping checkpoint {path}: it was written with config hash "
                   f"{meta.get('config_hash')}, the current config hashes to {config_hash}")
            log.warning(msg)
            warnings.warn(msg, CheckpointWarning, stacklevel=2)
            continue
        return f, state, meta
    return None


def prune_checkpoints(ckpt_dir: PathLike, keep: int) -> list[Path]:
    """Delete all but the newest ``keep`` checkpoints (npz + sidecar); return what was removed."""
    removed = []
    entries = list_checkpoints(ckpt_dir)
    if keep <= 0:
        return removed
    for _, p in entries[:-keep]:
        for q in (p, _sidecar(p)):
            try:
                q.unlink()
                removed.append(q)
            except FileNotFoundError:
                pass
    return removed
