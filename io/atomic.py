"""Atomic file writing: a killed process never leaves a half-written output file.

Every output of a shot (frame layers, state npz, VDB grids, checkpoints, ledgers, status
files) is first written to a temporary name in the *same directory* as its target
(``.<name>.tmp-<pid>``), flushed and fsynced, then moved into place with ``os.replace``
(atomic on POSIX and Windows for files on one file system). On failure the temporary file
is removed and the target is left untouched (either absent or the previous complete
version).

Usage::

    from wick.io.atomic import atomic_path, atomic_write_bytes, atomic_write_text

    atomic_write_text(out / "status.json", json.dumps(status))

    with atomic_path(out / "usd" / "frames" / "shot.0001.usd") as tmp:
        layer.Export(str(tmp))          # any writer that takes a file name

Writers that pick the format from the file extension (USD, ``numpy.savez``) must be given
the temporary name with the right suffix: ``atomic_path`` keeps the target's extension
(``.shot.0001.tmp-<pid>.usd``), and ``numpy.savez`` does not append ``.npz`` to a name that
already ends with it.
"""

from __future__ import annotations

import contextlib
import os
import re
from pathlib import Path
from typing import Iterator, Union

PathLike = Union[str, os.PathLike]

__all__ = ["atomic_path", "atomic_write_bytes", "atomic_write_text", "temp_name_for", "fsync_dir",
           "remove_stale_temps"]


def temp_name_for(path: PathLike) -> Path:
    """Temporary sibling of ``path``: ``<dir>/.<stem>.tmp-<pid><suffix>``.

    The (last) suffix of the target is kept at the end so that writers choosing a format from
    the extension (``Sdf.Layer.Export``, ``numpy.savez``, OpenVDB) still work. The leading dot
    hides the file from globbing such as ``*.usd``, so a half-written temporary is never
    mistaken for a frame.
    """
    p = Path(path)
    suffix = p.suffix  # last one only: "shot.0001.usd" -> ".shot.0001.tmp-<pid>.usd"
    stem = p.name[: len(p.name) - len(suffix)] if suffix else p.name
    return p.with_name(f".{stem}.tmp-{os.getpid()}{suffix}")


def fsync_dir(directory: PathLike) -> None:
    """fsync a directory so that a rename inside it survives a power loss (POSIX only)."""
    if os.name != "posix":
        return
    try:
        fd = os.open(str(directory), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _fsync_file(path: Path) -> None:
    try:
        fd = os.open(str(path), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: PathLike, *, fsync: bool = True) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success fsync it and ``os.replace`` it onto
    ``path``; on any exception remove it and re-raise (the target is left as it was).

    The parent directory is created if missing. The body must write a complete file at the
    yielded path (it may also leave it absent, which is an error: ``FileNotFoundError``).
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_name_for(target)
    try:
        if tmp.exists():  # stale leftover of an earlier process with the same pid
            tmp.unlink()
        yield tmp
        if not tmp.exists():
            raise FileNotFoundError(f"atomic_path: the writer did not create {tmp} for {target}")
        if fsync:
            _fsync_file(tmp)
        os.replace(tmp, target)
        if fsync:
            fsync_dir(target.parent)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


def atomic_write_bytes(path: PathLike, data: bytes, *, fsync: bool = True) -> Path:
    """Write ``data`` to ``path`` atomically; return the target path."""
    target = Path(path)
    with atomic_path(target, fsync=fsync) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            if fsync:
                os.fsync(f.fileno())
    return target


def atomic_write_text(path: PathLike, text: str, *, encoding: str = "utf-8", fsync: bool = True) -> Path:
    """Write ``text`` to ``path`` atomically (``encoding``, default UTF-8); return the target."""
    return atomic_write_bytes(path, text.encode(encoding), fsync=fsync)


_TMP_RE = re.compile(r"^\..+\.tmp-(\d+)(\.[^.]*)?$")


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True  # exists (another user) or unknown: leave it
    return True


def remove_stale_temps(directory: PathLike, recursive: bool = True) -> list:
    """Delete temporaries (``.<stem>.tmp-<pid><ext>``) left by processes that no longer run
    (killed mid-write); return the removed paths. Temporaries of live processes are kept."""
    root = Path(directory)
    if not root.is_dir():
        return []
    removed = []
    it = root.rglob(".*.tmp-*") if recursive else root.glob(".*.tmp-*")
    for p in it:
        m = _TMP_RE.match(p.name)
        if m and p.is_file() and not _pid_alive(int(m.group(1))):
            with contextlib.suppress(OSError):
                p.unlink()
                removed.append(p)
    return removed
