"""Shot runner: config -> scene -> Simulation -> per-frame outputs, with progress and a summary.

Frame f shows the state at t = (f - frame_start) / fps: the first frame is the initial state
(sources that start at t = 0 already emitted), so USD time code f of an animated collider
asset lines up with solver time t.
"""

from __future__ import annotations

import csv
import io as _pyio
import json
import os
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .atomic import atomic_path, atomic_write_text
from .config import ConfigError, ShotConfig, resolved_yaml
from .farm import GracefulStop, ShotCheckpoints, write_status
from wick.solver.health import SimulationBlowUp


class OutputError(Exception):
    """An output file could not be written (disk full, permissions); exit code 1.

    The message names the path; frames written before it are complete (atomic writes).
    `errno` and `filename` are those of the OSError."""

    def __init__(self, message: str, errno: int | None = None, filename: str | None = None):
        super().__init__(message)
        self.errno, self.filename = errno, filename


def _output_error(e: OSError, path: Path, frame: int | None = None) -> OutputError:
    target = getattr(e, "filename", None) or path
    what = f"frame {frame} " if frame is not None else ""
    reason = e.strerror or str(e) or type(e).__name__
    return OutputError(f"cannot write {what}output {target}: {reason}", e.errno, str(target))


@dataclass
class RunResult:
    out_dir: Path
    root_usd: Path | None
    frames_written: list = field(default_factory=list)
    particles: int = 0
    ms_per_frame: float = 0.0
    ledger: dict = field(default_factory=dict)
    device: str = "cpu"
    status: str = "done"
    """done | resumable (stopped by SIGTERM after writing a checkpoint)."""
    frames_skipped: list = field(default_factory=list)
    """Frames already complete in the output folder (not rewritten; --force recomputes)."""
    resumed_from: int | None = None
    """Frame of the checkpoint the run continued from (None: from the first frame)."""
    checkpoint: Path | None = None
    """Last checkpoint written by this run."""


def apply_determinism(cfg: ShotConfig):
    """shot.deterministic -> wp.config.deterministic, shot.deterministic_max_records ->
    wp.config.deterministic_max_records (set before any kernel module is created: Warp takes
    both from the config when it creates a module)."""
    import warp as wp

    mode = getattr(wp.config, "DeterministicMode", None)
    if mode is None:
        if cfg.shot.deterministic:
            import warnings

            warnings.warn("this Warp has no deterministic mode; shot.deterministic ignored", RuntimeWarning)
        return
    wp.config.deterministic = mode.RUN_TO_RUN if cfg.shot.deterministic else mode.NOT_GUARANTEED
    if hasattr(wp.config, "deterministic_max_records"):
        # the floor of every deterministic atomic buffer (docs/reliability.md): only with the mode on
        wp.config.deterministic_max_records = int(cfg.shot.deterministic_max_records) if cfg.shot.deterministic else 0


def resolve_device(requested: str | None) -> str:
    import warp as wp

    from .cli import quiet_warp

    quiet_warp()
    wp.init()
    req = (requested or "auto").lower()
    if req == "auto":
        return "cuda:0" if wp.is_cuda_available() else "cpu"
    if req.startswith("cuda"):
        if not wp.is_cuda_available():
            raise ConfigError("device 'cuda' requested but no CUDA device is available", "shot.device", None)
        return req if ":" in req else "cuda:0"
    return "cpu"


def output_dir(cfg: ShotConfig, override: str | None) -> Path:
    if override:
        return Path(override)
    if cfg.output.dir:
        return Path(cfg.output.dir)
    return Path("out") / cfg.shot.name


def parse_frames(text: str | None, cfg: ShotConfig) -> list[int]:
    if not text:
        return list(cfg.frames)
    try:
        if "-" in text.strip("-"):
            a, b = text.split("-", 1)
            lo, hi = int(a), int(b)
        else:
            lo = hi = int(text)
    except ValueError:
        raise ConfigError(f"--frames '{text}' must look like 1001-1048", "--frames") from None
    if lo > hi or lo < cfg.shot.frame_start or hi > cfg.shot.frame_end:
        raise ConfigError(f"--frames {lo}-{hi} is outside the shot range {cfg.shot.frame_start}-{cfg.shot.frame_end}",
                          "--frames")
    return list(range(lo, hi + 1))


def state_path(out: Path, shot: str, frame: int) -> Path:
    return out / "states" / f"{shot}.{frame:04d}.npz"


def _write_npz(path: Path, arrays: dict):
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **{k: np.asarray(v) for k, v in arrays.items()})


class _Progress:
    """A per-frame progress bar with ETA and live particle count (stderr)."""

    def __init__(self, total: int, enabled: bool):
        self.total, self.done, self.t0 = total, 0, time.perf_counter()
        self.enabled = enabled
        self.tty = sys.stderr.isatty()

    def update(self, frame: int, particles: int, extra: str = ""):
        self.done += 1
        if not self.enabled:
            return
        el = time.perf_counter() - self.t0
        eta = el / self.done * (self.total - self.done)
        width = 28
        fill = int(width * self.done / max(self.total, 1))
        bar = "#" * fill + "-" * (width - fill)
        line = (f"[{bar}] {self.done}/{self.total} frame {frame} | {particles} particles | "
                f"{1000 * el / self.done:.0f} ms/frame | ETA {eta:5.1f} s{extra}")
        end = "\r" if self.tty and self.done < self.total else "\n"
        print(line, end=end, file=sys.stderr, flush=True)
        # farm-friendly progress line (OpenJD reads it from stdout)
        if (os.environ.get("OPENJD_SESSION_ID") or os.environ.get("OPENJD_SESSION_WORKING_DIR")
                or os.environ.get("WICK_OPENJD_PROGRESS")):
            print(f"openjd_progress: {100.0 * self.done / max(self.total, 1):.1f}", flush=True)


def _topologies(sim, scene):
    cloth_topo = {}
    if hasattr(sim.cloth, "topology"):
        for name, (counts, idx) in sim.cloth.topology().items():
            cloth_topo[name] = (np.asarray(counts), np.asarray(idx))
    col_topo = {}
    for c in scene.colliders:
        if c.triangles is not None:
            col_topo[c.name] = (np.full(len(c.triangles), 3, np.int32), np.asarray(c.triangles).reshape(-1))
    return cloth_topo, col_topo


def run_shot(cfg: ShotConfig, out_dir: str | os.PathLike | None = None, frames: list[int] | None = None,
             device: str | None = None, force: bool = False, resume: bool = False, progress: bool = True,
             echo=print) -> RunResult:
    from wick.solver.simulation import Simulation

    from .scene_builder import build_scene

    t_start = time.perf_counter()
    frames = list(frames) if frames else list(cfg.frames)
    out = output_dir(cfg, out_dir)
    dev = resolve_device(device or cfg.shot.device)

    # 1. everything that can fail on bad input happens before any output is touched
    scene = build_scene(cfg)
    from .resources import check_memory

    check_memory(scene, dev)  # refuse (exit 2) a shot that cannot fit, before allocating (issue 8)
    resolved = resolved_yaml(cfg)
    prev_cfg = out / "resolved_config.yaml"
    ckpts = ShotCheckpoints(cfg, out, resume=resume, force=force)  # reads prev_cfg: before it is rewritten
    if prev_cfg.exists() and not force:
        if prev_cfg.read_text() != resolved and not resume:
            raise ConfigError(f"output folder {out} holds results of a different config; "
                              "pass --force to overwrite or choose another --out", str(prev_cfg))
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(prev_cfg, resolved)

    apply_determinism(cfg)
    sim = Simulation(scene, dev)
    shot = cfg.shot.name
    cloth_topo, col_topo = _topologies(sim, scene)
    writer = None
    if cfg.output.usd:
        from wick.io.usd_out import UsdCacheWriter

        writer = UsdCacheWriter(out, shot, cfg.shot.fps, cfg.shot.frame_start, cfg.shot.frame_end,
                                cfg.world.meters_per_unit, cfg.world.up_axis, cloth_topo, col_topo)
        writer.write_static()
    _write_meta(out, cfg, cloth_topo, col_topo, scene)

    ledger_rows, timing_rows = [], []
    prog = _Progress(len(frames), progress)
    wanted = set(frames)
    last = max(frames)
    # Checkpoints / resume (issue 6): frames an earlier run completed are not rewritten, and the
    # run continues from the newest valid checkpoint before the first frame still to write.
    skipped = ckpts.complete_frames(frames)
    todo = sorted(wanted - skipped)
    frame = cfg.shot.frame_start
    restored = ckpts.restore(sim, before=todo[0]) if todo else None
    if not todo:
        echo(f"wick: all {len(frames)} frames in {out} are complete; nothing to simulate (--force recomputes)")
        last = frame - 1
    if restored is not None:
        ck_frame, ck_meta = restored
        frame = ck_frame + 1
        ledger_rows = [r for r in ck_meta.get("ledger_rows", []) if r["frame"] <= ck_frame]
        timing_rows = [r for r in ck_meta.get("timing_rows", []) if r["frame"] <= ck_frame]
        prog.done = sum(1 for f in frames if f <= ck_frame)
        echo(f"wick: resuming after checkpoint frame {ck_frame} ({ckpts.dir})")
    else:
        sim.prime()
    write_status(out, "running", frame=frame, pid=os.getpid())
    sim_ms = []
    state = None
    written = []
    ckpt_path = None
    stopped = False
    output = _FrameOutput(out, shot, writer, cfg.output.states, cfg.output.overlap)
    # shot.pipelined_frames: frame N's checks and output copies are read on the host while
    # frame N + 1 simulates (its substeps queued before N's checks run). Not ahead of a
    # checkpoint (it must hold frame N's state), of the last frame, or once a stop is asked for.
    pipelined = bool(getattr(cfg.shot, "pipelined_frames", True))
    ahead = None  # the FrameEnd of frame + 1, queued ahead (its substeps are on the device)

    def blow_up(e):
        output.drain()  # the frames before the blow-up are on disk before it is reported
        last_ck = ckpt_path  # written by this run, or the one it resumed from
        if last_ck is None and restored is not None:
            from wick.io.checkpoint import checkpoint_path

            last_ck = checkpoint_path(ckpts.dir, restored[0])
        e.locate(frame, last_ck)
        _safe_status(out, "failed", frame=frame, stage=e.stage, error=str(e),
                     checkpoint=str(last_ck) if last_ck else None)

    with GracefulStop() as stop, output:
        while frame <= last:
            t0 = time.perf_counter()
            state = None
            led = None
            sim_time = None
            if frame > cfg.shot.frame_start:
                want = frame in wanted and frame not in skipped
                try:
                    end = ahead
                    if end is None:
                        sim.advance_frame()
                        end = sim.begin_frame_end(state=want)
                    ahead = None
                    go_ahead = pipelined and frame < last and not ckpts.due(frame, last) and not stop.requested
                    if go_ahead:
                        sim.advance_frame()  # frame + 1, queued behind this frame's copies
                    state = sim.finish_frame_end(end)  # waits for this frame's copies only
                    led, sim_time = end.ledger, end.time
                    if go_ahead:
                        nxt = frame + 1
                        ahead = sim.begin_frame_end(state=nxt in wanted and nxt not in skipped)
                except SimulationBlowUp as e:
                    blow_up(e)
                    raise
            t_sim = time.perf_counter()
            if frame in wanted:
                if frame not in skipped:
                    if state is None:  # (the first frame: the initial state, not simulated)
                        state = sim.frame_state()  # device -> host copy (the writer gets its own arrays)
                    led = _state_ledger(state) or led  # (read with it: no second read of the device)
                    row = {"frame": frame, "simulate_ms": 1000 * (t_sim - t0), "output_ms": 0.0}
                    output.submit(frame, state, row)  # raises the OutputError of the previous frame, if any
                    written.append(frame)
                    timing_rows.append(row)
                if led is None:
                    led = sim.ledger()
                ledger_rows.append({"frame": frame, "time": float(sim.time if sim_time is None else sim_time), **led})
                sim_ms.append(1000 * (time.perf_counter() - t0))
                prog.update(frame, int(len(state.get("liquid_x", ()))) if state else 0)
            if ahead is not None:  # (neither a checkpoint nor a stop was due when it was queued)
                frame += 1
                continue
            if ckpts.due(frame, last) or (stop.requested and frame < last):
                output.drain()  # a checkpoint never claims a frame whose files are not on disk
                try:
                    ckpt_path = ckpts.save(sim, frame, ledger_rows=ledger_rows, timing_rows=timing_rows)
                except OSError as e:
                    err = _output_error(e, ckpts.dir, frame)
                    _safe_status(out, "failed", frame=frame, error=str(err))
                    raise err from e
            if stop.requested and frame < last:
                stopped = True
                break
            frame += 1
        output.drain()

    _write_csv(out / "ledger.csv", ledger_rows)
    _write_csv(out / "timings.csv", timing_rows)
    root = None
    if writer is not None:
        done = sorted(f for f in cfg.frames if (out / "usd" / "frames" / f"{shot}.{f:04d}.usd").exists())
        root = writer.write_root(done)
    if stopped:
        write_status(out, "resumable", frame=frame, checkpoint=str(ckpt_path),
                     resume=f"wick run <shot.yaml> --out {out} --resume")
        echo(f"wick: stopped by signal after frame {frame}; checkpoint {ckpt_path}; "
             f"status resumable (re-run with --resume)")
        print(f"openjd_status: resumable after frame {frame}", flush=True)
    else:
        _maybe_export_volumes(cfg, out, _volume_frames(out, shot, frames, written), echo)
        write_status(out, "complete", frame=last if todo else max(frames))
    led = sim.ledger()
    res = RunResult(out_dir=out, root_usd=root, frames_written=written,
                    particles=int(len(state.get("liquid_x", ()))) if state else 0,
                    ms_per_frame=float(np.mean(sim_ms)) if sim_ms else 0.0, ledger=led, device=dev,
                    status="resumable" if stopped else "done", frames_skipped=sorted(skipped),
                    resumed_from=restored[0] if restored else None, checkpoint=ckpt_path)
    res.wall_s = time.perf_counter() - t_start
    return res


class _FrameOutput:
    """Writes a frame's USD layer and state file, on one writer thread while the next frame
    simulates (`output.overlap`, default on), or in turn.

    At most one frame is in flight: `submit` first waits for the previous one, so its
    OutputError (a full disk, naming the file) is raised before anything else is written and
    the frames before it stay whole (atomic writes). `drain` waits for the frame in flight:
    before a checkpoint, a reported blow-up, the end of the shot. The state arrays handed over
    are the frame's own host copies (`Simulation.frame_state`), so the simulation may go on
    while they are written. On a GPU the simulation of the next frame runs meanwhile (its
    launches need the interpreter only briefly); on the CPU Warp's kernels release the GIL
    (ctypes calls), so there too the two overlap."""

    def __init__(self, out: Path, shot: str, writer, states: bool, overlap: bool):
        self.out, self.shot, self.writer, self.states = out, shot, writer, states
        self._pool = None
        if overlap:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="wick-output")
        self._pending = None

    def _write(self, frame: int, state: dict, row: dict):
        t0 = time.perf_counter()
        target = self.out
        try:
            if self.writer is not None:
                target = self.out / "usd" / "frames" / f"{self.shot}.{frame:04d}.usd"
                self.writer.write_frame(frame, state)
            if self.states:
                target = state_path(self.out, self.shot, frame)
                _write_npz(target, state)
        except OSError as e:  # disk full: earlier frames stay whole (atomic writes)
            err = _output_error(e, target, frame)
            _safe_status(self.out, "failed", frame=frame, error=str(err))
            raise err from e
        row["output_ms"] = 1000 * (time.perf_counter() - t0)

    def submit(self, frame: int, state: dict, row: dict):
        self.drain()
        if self._pool is None:
            self._write(frame, state, row)
        else:
            self._pending = self._pool.submit(self._write, frame, state, row)

    def drain(self):
        """Wait for the frame in flight; raise its OutputError."""
        fut, self._pending = self._pending, None
        if fut is not None:
            fut.result()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        try:
            if exc_type is not None and self._pending is not None:
                try:  # already failing: still finish the frame in flight, report the first error
                    self.drain()
                except Exception:
                    pass
        finally:
            if self._pool is not None:
                self._pool.shutdown(wait=True)
        return False


def _safe_status(out: Path, status: str, **fields):
    """write_status that never masks the original error (the disk may be full)."""
    try:
        write_status(out, status, **fields)
    except OSError:
        pass


def _volume_frames(out: Path, shot: str, frames: list, written: list) -> list:
    """Frames whose volumes are due: written by this run, or complete but without a VDB yet."""
    new = set(written)
    return [f for f in frames if f in new or not (out / "vdb" / f"{shot}.liquid.{f:04d}.vdb").exists()]


def _maybe_export_volumes(cfg, out, frames, echo):
    if cfg.output.vdb.enabled is False or not cfg.output.states or not frames:
        return
    try:
        from . import export_volumes as ev
    except ImportError:
        return
    if not ev.have_openvdb():
        if cfg.output.vdb.enabled is True:
            raise RuntimeError("output.vdb.enabled is true but OpenVDB (python3-openvdb) is not installed")
        echo("wick: OpenVDB not installed here; run `wick export-volumes` on a machine with it")
        return
    ev.export_volumes(out, frames=list(frames), vdb_cfg=cfg.output.vdb)


def _write_meta(out: Path, cfg: ShotConfig, cloth_topo: dict, col_topo: dict, scene):
    meta = {
        "shot": cfg.shot.name, "fps": cfg.shot.fps, "frames": [cfg.shot.frame_start, cfg.shot.frame_end],
        "meters_per_unit": cfg.world.meters_per_unit, "up_axis": cfg.world.up_axis,
        "cloth_topology": {n: {"faceVertexCounts": np.asarray(c).tolist(), "faceVertexIndices": np.asarray(i).tolist()}
                           for n, (c, i) in cloth_topo.items()},
        "colliders": {n: {"faceVertexCounts": np.asarray(c).tolist(), "faceVertexIndices": np.asarray(i).tolist()}
                      for n, (c, i) in col_topo.items()},
        "s_max": cfg.porous.s_max, "particle_radius": cfg.liquid.particle_radius,
        "vdb": cfg.output.vdb.model_dump(mode="json"),
    }
    (out / "states").mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "states" / "meta.json", json.dumps(meta))


def _state_ledger(state: dict) -> dict:
    """The mass ledger a frame's state carries (`ledger_<key>` of Simulation.frame_state), as
    `Simulation.ledger()` returns it (the keys in the same order, host floats)."""
    return {k[len("ledger_"):]: float(v) for k, v in state.items() if k.startswith("ledger_")}


def _write_csv(path: Path, rows: list[dict]):
    if not rows:
        return
    keys = list(rows[0].keys())
    for r in rows[1:]:
        for k in r:
            if k not in keys:
                keys.append(k)
    buf = _pyio.StringIO()
    w = csv.DictWriter(buf, fieldnames=keys)
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{v:.9g}" if isinstance(v, float) else v) for k, v in r.items()})
    atomic_write_text(path, buf.getvalue())
