"""Render-farm support: Open Job Description job bundles with wedges, and the farm task commands.

``wick farm bundle SHOT.yaml [--wedge key=v1,v2,...]... [--zip] [--chunk N] -o BUNDLE/``
writes a job bundle that any OpenJD farm runs (AWS Deadline Cloud, the ``openjd`` CLI)::

    BUNDLE/template.yaml           OpenJD job template (jobtemplate-2023-09, TASK_CHUNKING)
    BUNDLE/parameter_values.yaml   job parameter values (Deadline Cloud bundle format)
    BUNDLE/openjd_parameters.json  the same values as a plain mapping (openjd run -p file://...)
    BUNDLE/shot.yaml               the resolved shot config (all layers, no wedge overrides)
    BUNDLE/wedges.json             wedge index -> its config overrides {"dotted.key": value}
    BUNDLE/wedges/wedge_<WWWW>.yaml  the resolved config of each wedge
    BUNDLE/bundle.json             manifest: shot, frames, device, wedge mode and folders

Steps of the job:

* **Simulate** — one task per wedge (task parameter ``Wedge``, INT); runs
  ``wick farm task simulate`` which resumes from the newest valid checkpoint of that wedge's
  output folder, prints ``openjd_progress:`` lines and, on the farm's cancel notice (SIGTERM),
  finishes the current frame, writes a checkpoint and exits 0 (resumable).
  Needs ``amount.worker.gpu >= 1`` when the shot's device is ``cuda``/``cuda:N``.
* **ExportVolumes** — per wedge x frame chunk (``Frame`` is ``CHUNK[INT]``, TASK_CHUNKING
  extension, contiguous chunks of ``ChunkSize`` frames); depends on Simulate.
* **Assemble** — per wedge: lighting root layer and previews; depends on ExportVolumes.

Each wedge writes to ``<OutputRoot>/wedge_<WWWW>/``. The template is validated with
``openjd.model`` (decoded, and a job created from the parameter values) before anything is
written; an invalid bundle is refused with :class:`BundleError`.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Optional, Sequence

import yaml

from .atomic import atomic_write_text

__all__ = [
    "BundleError",
    "WedgeError",
    "Wedge",
    "parse_wedge_spec",
    "expand_wedges",
    "build_job_template",
    "validate_job_template",
    "write_bundle",
    "register",
    "main",
    "GracefulStop",
    "print_progress",
    "write_status",
    "parse_frame_chunk",
    "wedge_dirname",
    "ShotCheckpoints",
    "sim_config_hash",
]

TEMPLATE_VERSION = "jobtemplate-2023-09"
EXTENSIONS = ["TASK_CHUNKING"]
NOTIFY_PERIOD_S = 300
"""Seconds between the cancel notice (SIGTERM) and the kill: time to finish a frame."""
MAX_CHUNK = 150
"""Largest chunk the TASK_CHUNKING extension allows (``chunks.defaultTaskCount``)."""


class BundleError(Exception):
    """A bundle that cannot be written (invalid template, bad wedge, bad output folder)."""


class WedgeError(BundleError):
    """A bad ``--wedge`` spec. ``key`` names the config key at fault."""

    def __init__(self, message: str, key: Optional[str] = None):
        self.key = key
        super().__init__(f"--wedge '{key}': {message}" if key else f"--wedge: {message}")


# ======================================================================================
# Wedges
# ======================================================================================
def _split_top_level(text: str, sep: str = ",") -> list[str]:
    """Split at ``sep`` outside brackets/quotes: ``[0,-9.8,0],[0,-5,0]`` -> two items."""
    out, depth, cur, quote = [], 0, [], None
    for ch in text:
        if quote:
            cur.append(ch)
            if ch == quote:
                quote = None
            continue
        if ch in "'\"":
            quote = ch
        elif ch in "[{(":
            depth += 1
        elif ch in "]})":
            depth -= 1
        if ch == sep and depth == 0:
            out.append("".join(cur))
            cur = []
        else:
            cur.append(ch)
    out.append("".join(cur))
    return out


def parse_wedge_spec(spec: str) -> tuple[str, list[str]]:
    """``"liquid.viscosity=0.01,0.05"`` -> ``("liquid.viscosity", ["0.01", "0.05"])``.

    Values stay YAML text (as in ``--set``); lists may be given in brackets
    (``world.gravity=[0,-9.81,0],[0,-4,0]``). Raises WedgeError for an empty key or list.
    """
    if "=" not in spec:
        raise WedgeError(f"'{spec}' must look like dotted.key=v1,v2,...", spec.strip() or None)
    key, _, raw = spec.partition("=")
    key = key.strip()
    if not key or any(not p for p in key.split(".")):
        raise WedgeError(f"'{spec}' has an empty key")
    values = [v.strip() for v in _split_top_level(raw)] if raw.strip() else []
    if not values or any(v == "" for v in values):
        raise WedgeError("empty value list (give at least one value, no empty items)", key)
    return key, values


class Wedge:
    """One point of a parameter sweep: its index, overrides (YAML text) and parsed values."""

    def __init__(self, index: int, overrides: list[tuple[str, str]]):
        self.index = index
        self.overrides = overrides
        """[(dotted.key, YAML text of the value)] in --wedge order."""

    @property
    def set_args(self) -> list[str]:
        """The overrides as ``--set`` strings."""
        return [f"{k}={v}" for k, v in self.overrides]

    @property
    def values(self) -> dict:
        """{dotted.key: parsed value} (YAML-parsed, as load_config reads ``--set``)."""
        return {k: yaml.safe_load(v) for k, v in self.overrides}

    @property
    def dirname(self) -> str:
        return wedge_dirname(self.index)

    def __repr__(self):
        return f"Wedge({self.index}, {self.set_args})"


def wedge_dirname(index: int) -> str:
    """Output / config name of wedge ``index``: ``wedge_0000``."""
    return f"wedge_{int(index):04d}"


def expand_wedges(specs: Sequence[str], zip_mode: bool = False) -> list[Wedge]:
    """All wedges of ``--wedge`` specs: Cartesian product (first key slowest), or zipped.

    No specs gives one wedge with no overrides. A key given twice, or (``zip_mode``) lists of
    different lengths, raise WedgeError.
    """
    parsed = [parse_wedge_spec(s) for s in specs]
    keys = [k for k, _ in parsed]
    for k in keys:
        if keys.count(k) > 1:
            raise WedgeError("given more than once", k)
    if not parsed:
        return [Wedge(0, [])]
    if zip_mode:
        n = {len(v) for _, v in parsed}
        if len(n) != 1:
            lens = ", ".join(f"{k}: {len(v)}" for k, v in parsed)
            raise WedgeError(f"--zip needs value lists of equal length ({lens})", parsed[0][0] if len(parsed) == 1 else
                             next(k for k, v in parsed if len(v) != len(parsed[0][1])))
        combos = list(zip(*[v for _, v in parsed]))
    else:
        combos = list(itertools.product(*[v for _, v in parsed]))
    return [Wedge(i, list(zip(keys, combo))) for i, combo in enumerate(combos)]


def _validate_wedges(shot: Path, wedges: list[Wedge], base_set: Sequence[str]):
    """Load every wedge's config through ``load_config``; return the configs.

    A ConfigError is re-raised as WedgeError naming the wedge key it concerns.
    """
    from .config import ConfigError, load_config

    configs = []
    for w in wedges:
        try:
            configs.append(load_config(shot, list(base_set) + w.set_args))
        except ConfigError as e:
            key = getattr(e, "key", None)
            wkeys = [k for k, _ in w.overrides]
            hit = None
            if key:
                hit = next((k for k in wkeys if key == k or key.startswith(k + ".") or k.startswith(key + ".")), None)
            if hit is None and getattr(e, "file", None) != "--set":
                raise BundleError(f"shot config: {e}") from None
            raise WedgeError(f"wedge {w.index} ({', '.join(w.set_args)}): {e}", hit or key) from None
    return configs


# ======================================================================================
# Template
# ======================================================================================
def _needs_gpu(device: str) -> bool:
    return str(device).startswith("cuda")


def build_job_template(*, name: str, n_wedges: int, frame_start: int, frame_end: int,
                       chunk: int, gpu: bool, notify_period: int = NOTIFY_PERIOD_S) -> dict:
    """The OpenJD job template (a plain dict, ``jobtemplate-2023-09``)."""
    wedge_param = {"name": "Wedge", "type": "INT", "range": list(range(n_wedges))}
    common = ["--bundle", "{{Param.BundleDir}}", "--output-root", "{{Param.OutputRoot}}",
              "--wedge", "{{Task.Param.Wedge}}"]
    simulate: dict = {
        "name": "Simulate",
        "description": "Simulate one wedge (resumes from its newest valid checkpoint).",
        "parameterSpace": {"taskParameterDefinitions": [wedge_param]},
        "script": {
            "actions": {
                "onRun": {
                    "command": "{{Param.WickCommand}}",
                    "args": ["farm", "task", "simulate"] + common,
                    "cancelation": {"mode": "NOTIFY_THEN_TERMINATE", "notifyPeriodInSeconds": int(notify_period)},
                }
            }
        },
    }
    if gpu:
        simulate["hostRequirements"] = {"amounts": [{"name": "amount.worker.gpu", "min": 1}]}
    export = {
        "name": "ExportVolumes",
        "description": "Write the OpenVDB volumes of one wedge for a contiguous chunk of frames.",
        "parameterSpace": {
            "taskParameterDefinitions": [
                dict(wedge_param),
                {
                    "name": "Frame",
                    "type": "CHUNK[INT]",
                    "range": f"{int(frame_start)}-{int(frame_end)}",
                    "chunks": {"defaultTaskCount": "{{Param.ChunkSize}}", "rangeConstraint": "CONTIGUOUS"},
                },
            ]
        },
        "script": {
            "actions": {
                "onRun": {
                    "command": "{{Param.WickCommand}}",
                    "args": ["farm", "task", "export-volumes"] + common + ["--frames", "{{Task.Param.Frame}}"],
                    "cancelation": {"mode": "NOTIFY_THEN_TERMINATE", "notifyPeriodInSeconds": 30},
                }
            }
        },
        "dependencies": [{"dependsOn": "Simulate"}],
    }
    assemble = {
        "name": "Assemble",
        "description": "Lighting root layer and previews of one wedge.",
        "parameterSpace": {"taskParameterDefinitions": [dict(wedge_param)]},
        "script": {
            "actions": {
                "onRun": {
                    "command": "{{Param.WickCommand}}",
                    "args": ["farm", "task", "assemble"] + common,
                }
            }
        },
        "dependencies": [{"dependsOn": "ExportVolumes"}],
    }
    return {
        "specificationVersion": TEMPLATE_VERSION,
        "extensions": list(EXTENSIONS),
        "name": f"wick {name}",
        "description": f"wick shot '{name}': {n_wedges} wedge(s), frames {frame_start}-{frame_end}.",
        "parameterDefinitions": [
            {"name": "WickCommand", "type": "STRING", "default": "wick",
             "description": "The wick executable on the worker (name on PATH or full path)."},
            {"name": "BundleDir", "type": "PATH", "objectType": "DIRECTORY", "dataFlow": "IN", "default": ".",
             "description": "This job bundle (configs and wedges.json)."},
            {"name": "OutputRoot", "type": "PATH", "objectType": "DIRECTORY", "dataFlow": "OUT", "default": "output",
             "description": "Root of the wedge output folders (<OutputRoot>/wedge_<WWWW>)."},
            {"name": "ChunkSize", "type": "INT", "default": int(chunk), "minValue": 1, "maxValue": MAX_CHUNK,
             "description": "Frames per ExportVolumes task."},
        ],
        "steps": [simulate, export, assemble],
    }


def validate_job_template(template: dict, parameter_values: Optional[dict] = None,
                          template_dir: Optional[Path] = None):
    """Decode with ``openjd.model`` and create a job from ``parameter_values``; return the Job.

    Raises BundleError with openjd's message if the template or the values are invalid.
    """
    from openjd.model import (DecodeValidationError, create_job, decode_job_template,
                              preprocess_job_parameters)

    try:
        jt = decode_job_template(template=template, supported_extensions=EXTENSIONS)
    except (DecodeValidationError, ValueError, NotImplementedError) as e:
        raise BundleError(f"invalid OpenJD job template: {e}") from None
    tdir = Path(template_dir) if template_dir is not None else Path.cwd()
    try:
        values = preprocess_job_parameters(
            job_template=jt,
            job_parameter_values={k: str(v) for k, v in (parameter_values or {}).items()},
            job_template_dir=tdir,
            current_working_dir=tdir,
            allow_job_template_dir_walk_up=True,
        )
        job = create_job(job_template=jt, job_parameter_values=values)
    except (DecodeValidationError, ValueError, KeyError) as e:
        raise BundleError(f"OpenJD job cannot be created from the parameter values: {e}") from None
    return job


# ======================================================================================
# Bundle
# ======================================================================================
def _absolutize_assets(data: dict, base: Path) -> dict:
    """Make the USD file references of a resolved config absolute (the bundle lives elsewhere)."""
    for c in data.get("cloths") or []:
        usd = c.get("usd")
        if usd and usd.get("file") and not Path(usd["file"]).is_absolute():
            usd["file"] = str((base / usd["file"]).resolve())
    for c in data.get("colliders") or []:
        if c.get("type") == "usd" and c.get("file") and not Path(c["file"]).is_absolute():
            c["file"] = str((base / c["file"]).resolve())
    return data


def _config_yaml(cfg) -> str:
    from .config import base_dir

    data = _absolutize_assets(cfg.model_dump(mode="json"), base_dir(cfg))
    data.get("output", {}).pop("dir", None)  # the farm task gives each wedge its own folder
    return _dump_yaml(data)


def write_bundle(shot: str | os.PathLike, out_dir: str | os.PathLike, wedge_specs: Sequence[str] = (),
                 zip_mode: bool = False, chunk: int = 10, base_set: Sequence[str] = (),
                 wick_command: str = "wick", output_root: Optional[str] = None) -> Path:
    """Write the job bundle for ``shot`` into ``out_dir``; return its folder.

    ``base_set`` are ``--set`` overrides applied to every wedge. ``output_root`` is the default
    of the OutputRoot job parameter (``output`` inside the bundle if None). Raises WedgeError /
    BundleError (nothing is written then).
    """
    from .config import ConfigError, load_config

    shot = Path(shot)
    out = Path(out_dir)
    if not (1 <= int(chunk) <= MAX_CHUNK):
        raise BundleError(f"--chunk must be between 1 and {MAX_CHUNK} frames (got {chunk})")
    try:
        base_cfg = load_config(shot, list(base_set))
    except ConfigError as e:
        raise BundleError(f"shot config: {e}") from None
    wedges = expand_wedges(wedge_specs, zip_mode)
    configs = _validate_wedges(shot, wedges, base_set)

    devices = {c.shot.device for c in configs}
    frames = {(c.shot.frame_start, c.shot.frame_end) for c in configs}
    if len(frames) != 1:
        raise BundleError("wedges must share frame_start/frame_end (ExportVolumes chunks one frame range)")
    (f0, f1), = frames
    gpu = any(_needs_gpu(d) for d in devices)
    template = build_job_template(name=base_cfg.shot.name, n_wedges=len(wedges), frame_start=f0,
                                  frame_end=f1, chunk=int(chunk), gpu=gpu)
    params = {"WickCommand": wick_command, "BundleDir": str(out.resolve()),
              "OutputRoot": str(Path(output_root).resolve()) if output_root else str((out / "output").resolve()),
              "ChunkSize": int(chunk)}
    # Validate before writing anything: the decoded template, and a job made from the values.
    job = validate_job_template(template, params, template_dir=out.resolve())
    n_tasks = {s.name: sum(1 for _ in _iter_tasks(s)) for s in job.steps}

    if out.exists() and not out.is_dir():
        raise BundleError(f"-o {out} exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "template.yaml", "# wick job bundle (Open Job Description)\n"
                      + _dump_yaml(template))
    # parameter_values.yaml in the Deadline Cloud job bundle format; openjd_parameters.json as a
    # plain mapping for `openjd run template.yaml -p file://openjd_parameters.json`.
    pv = {"parameterValues": [{"name": k, "value": v} for k, v in params.items()]}
    atomic_write_text(out / "parameter_values.yaml", _dump_yaml(pv))
    atomic_write_text(out / "openjd_parameters.json", json.dumps(params, indent=2) + "\n")
    atomic_write_text(out / "shot.yaml", _config_yaml(base_cfg))
    for w, cfg in zip(wedges, configs):
        atomic_write_text(out / "wedges" / f"{w.dirname}.yaml", _config_yaml(cfg))
    atomic_write_text(out / "wedges.json",
                      json.dumps({str(w.index): w.values for w in wedges}, indent=2) + "\n")
    manifest = {
        "format": "wick-bundle-1",
        "shot": base_cfg.shot.name,
        "source": str(shot.resolve()),
        "set": list(base_set),
        "wedge_mode": "zip" if zip_mode else "product",
        "frames": [f0, f1],
        "device": sorted(devices),
        "gpu": gpu,
        "chunk": int(chunk),
        "tasks": n_tasks,
        "wedges": [{"index": w.index, "set": w.set_args, "config": f"wedges/{w.dirname}.yaml",
                    "output": w.dirname} for w in wedges],
    }
    atomic_write_text(out / "bundle.json", json.dumps(manifest, indent=2) + "\n")
    return out


class _NoAliasDumper(yaml.SafeDumper):
    """YAML without anchors/aliases (a template is read by people too)."""

    def ignore_aliases(self, data):
        return True


def _dump_yaml(data) -> str:
    return yaml.dump(data, Dumper=_NoAliasDumper, sort_keys=False)


def _iter_tasks(step):
    from openjd.model import StepParameterSpaceIterator

    return iter(StepParameterSpaceIterator(space=step.parameterSpace)) if step.parameterSpace else iter([None])


# ======================================================================================
# Farm tasks (what the template runs)
# ======================================================================================
def _load_bundle(bundle: str | os.PathLike) -> tuple[Path, dict]:
    b = Path(bundle)
    try:
        manifest = json.loads((b / "bundle.json").read_text())
    except (OSError, ValueError) as e:
        raise BundleError(f"{b} is not a wick job bundle (bundle.json: {e})") from None
    return b, manifest


def _wedge_config(bundle: Path, manifest: dict, wedge: int):
    from .config import load_config

    entries = {w["index"]: w for w in manifest["wedges"]}
    if wedge not in entries:
        raise BundleError(f"wedge {wedge} is not in the bundle (0..{len(entries) - 1})")
    return load_config(bundle / entries[wedge]["config"]), entries[wedge]["output"]


def parse_frame_chunk(text: str) -> list[int]:
    """OpenJD chunk / range expression (``1001-1010``, ``1001``, ``1-9:2,12``) -> frame list."""
    from openjd.model import IntRangeExpr

    return list(IntRangeExpr.from_str(str(text).strip()))


def print_progress(percent: float, status: Optional[str] = None, stream=None):
    """Print OpenJD progress / status lines (``openjd_progress: 42.0``, ``openjd_status: ...``)."""
    stream = stream or sys.stdout
    pct = max(0.0, min(100.0, float(percent)))
    if status:
        print(f"openjd_status: {status}", file=stream)
    print(f"openjd_progress: {pct:.1f}", file=stream, flush=True)


def write_status(out_dir: str | os.PathLike, status: str, **fields) -> Path:
    """``<out>/status.json`` = {"status": ..., "time": unix time, **fields}, written atomically.

    Status values used by the runner: ``running``, ``resumable`` (stopped on SIGTERM after a
    checkpoint; re-run with --resume), ``complete``, ``failed``.
    """
    data = {"status": status, "time": time.time()}
    data.update(fields)
    return atomic_write_text(Path(out_dir) / "status.json", json.dumps(data, indent=2, default=str) + "\n")


class GracefulStop:
    """SIGTERM (and SIGINT) -> a flag the frame loop polls between frames.

    ``with GracefulStop() as stop: for f in frames: ...; if stop.requested: checkpoint; break``.
    A second signal of the same kind is not swallowed: it gets the previous handler (so a stuck
    process can still be killed). Outside the main thread it does nothing (signals can only
    be handled there) and ``requested`` stays False.
    """

    def __init__(self, signals: Iterable[int] = (signal.SIGTERM,)):
        self.signals = list(signals)
        self.requested = False
        self.signum: Optional[int] = None
        self._old: dict = {}

    def _handler(self, signum, frame):
        if self.requested:  # second signal: previous behaviour
            old = self._old.get(signum, signal.SIG_DFL)
            signal.signal(signum, old)
            if callable(old):
                old(signum, frame)
            else:
                os.kill(os.getpid(), signum)
            return
        self.requested = True
        self.signum = signum
        print(f"openjd_status: stop requested (signal {signum}); finishing the current frame",
              flush=True)

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for s in self.signals:
                self._old[s] = signal.signal(s, self._handler)
        return self

    def __exit__(self, *exc):
        for s, old in self._old.items():
            signal.signal(s, old)
        self._old.clear()
        return False


# ======================================================================================
# Checkpoints and resume (used by pipeline.runner.run_shot)
# ======================================================================================
SIM_HASH_EXCLUDE = ("output", "shot.frame_end", "shot.device", "shot.name")
"""Config keys that do not change the simulated states: a checkpoint written under one value
resumes under another (extend a shot, change outputs, resume a CPU checkpoint on a GPU)."""


def sim_config_hash(cfg_or_dict) -> str:
    """SHA-256 of the config without :data:`SIM_HASH_EXCLUDE` (checkpoint compatibility)."""
    from wick.io.checkpoint import config_hash

    return config_hash(cfg_or_dict, exclude=SIM_HASH_EXCLUDE)


class ShotCheckpoints:
    """The checkpoint / resume / skip policy of one ``run_shot`` call.

    * checkpoints every ``output.checkpoint_every`` frames (0 = off), at the last frame of a
      run and on SIGTERM, into ``<out>/checkpoints/``, keeping ``output.keep_checkpoints``;
    * ``resume`` (and any re-run without ``force`` whose previous config simulates the same
      thing) starts from the newest valid checkpoint before the first frame still to write;
    * frames whose outputs all exist are not written again unless ``force``.
    """

    def __init__(self, cfg, out: Path, resume: bool = False, force: bool = False):
        from .config import ConfigError

        self.cfg, self.out = cfg, Path(out)
        self.dir = self.out / "checkpoints"
        self.every = int(cfg.output.checkpoint_every)
        self.keep = int(cfg.output.keep_checkpoints)
        self.hash = sim_config_hash(cfg)
        self.force = bool(force)
        self.resume = bool(resume)
        prev = self.out / "resolved_config.yaml"
        self.same_sim = False
        if prev.exists():
            try:
                self.same_sim = sim_config_hash(yaml.safe_load(prev.read_text()) or {}) == self.hash
            except yaml.YAMLError:
                self.same_sim = False
        if self.resume and prev.exists() and not self.same_sim and not self.force:
            raise ConfigError(f"--resume: {self.out} was simulated with a different config "
                              "(only output.*, shot.frame_end and shot.device may change); "
                              "pass --force to start over", str(prev))
        self.reuse = self.same_sim and not self.force
        """Reuse earlier outputs and checkpoints of this folder."""
        if self.out.is_dir():  # temporaries of a killed earlier run (never complete files)
            from .atomic import remove_stale_temps

            remove_stale_temps(self.out)

    # -- frames ------------------------------------------------------------------------
    def frame_complete(self, frame: int) -> bool:
        """Every output of ``frame`` exists (they are written atomically, so present = whole)."""
        shot = self.cfg.shot.name
        paths = []
        if self.cfg.output.usd:
            paths.append(self.out / "usd" / "frames" / f"{shot}.{frame:04d}.usd")
        if self.cfg.output.states:
            paths.append(self.out / "states" / f"{shot}.{frame:04d}.npz")
        return bool(paths) and all(p.exists() for p in paths)

    def complete_frames(self, frames: Iterable[int]) -> set:
        if not self.reuse:
            return set()
        return {f for f in frames if self.frame_complete(f)}

    # -- checkpoints -------------------------------------------------------------------
    def restore(self, sim, before: int) -> Optional[tuple[int, dict]]:
        """Load the newest valid checkpoint with frame < ``before`` into ``sim``.

        Returns ``(frame, meta)`` or None (start from the first frame). Only when resuming or
        reusing the folder.
        """
        from wick.io.checkpoint import load_latest_valid

        if not (self.resume or self.reuse) or self.force:
            return None
        got = load_latest_valid(self.dir, config_hash=self.hash, max_frame=before - 1)
        if got is None:
            return None
        frame, state, meta = got
        sim.load_state_dict(state)
        return frame, meta

    def due(self, frame: int, last: int) -> bool:
        """Write a checkpoint after ``frame``? (every N frames from frame_start, and at the end)."""
        if self.every <= 0 or frame <= self.cfg.shot.frame_start:
            return False
        return (frame - self.cfg.shot.frame_start) % self.every == 0 or frame == last

    def save(self, sim, frame: int, **meta) -> Path:
        """Checkpoint the state after ``frame`` (``meta`` goes into the sidecar; JSON-able)."""
        from wick.io.checkpoint import write_checkpoint

        m = {"config_hash": self.hash, "shot": self.cfg.shot.name, "time": float(sim.time)}
        m.update(meta)
        return write_checkpoint(self.dir, frame, sim.state_dict(), m, keep=self.keep)


def task_simulate(bundle, output_root, wedge: int, device: Optional[str] = None) -> int:
    """Simulate one wedge into ``<output_root>/wedge_<WWWW>``, resuming from its checkpoints."""
    from .runner import run_shot

    b, manifest = _load_bundle(bundle)
    cfg, name = _wedge_config(b, manifest, int(wedge))
    out = Path(output_root) / name
    print(f"openjd_status: wedge {wedge} -> {out}", flush=True)
    os.environ["WICK_OPENJD_PROGRESS"] = "1"  # the runner prints openjd_progress: lines
    # Volumes are the ExportVolumes step's job (a GPU node may lack OpenVDB; no double work).
    cfg.output.vdb.enabled = False
    res = run_shot(cfg, out, device=device, resume=True)
    print(f"openjd_status: wedge {wedge} {getattr(res, 'status', 'done')}", flush=True)
    return 0


def task_export_volumes(bundle, output_root, wedge: int, frames: str) -> int:
    """Export the volumes of frames ``frames`` (a chunk like ``1001-1010``) of one wedge.

    Only the VDB files of the chunk are written (chunks run in parallel); the USD volume and
    lighting layers over all frames are written once by the Assemble task.
    """
    from .export_volumes import BadInput, export_volumes

    b, manifest = _load_bundle(bundle)
    cfg, name = _wedge_config(b, manifest, int(wedge))
    out = Path(output_root) / name
    frame_list = parse_frame_chunk(frames)
    done = []

    def _progress(frame, _summary):
        done.append(frame)
        print_progress(100.0 * len(done) / len(frame_list))

    try:
        export_volumes(out, frames=frame_list, vdb_cfg=cfg.output.vdb, layers=False, progress=_progress)
    except BadInput as e:
        raise BundleError(f"wedge {wedge}: {e}") from None
    print_progress(100.0, f"volumes written for frames {frames}")
    return 0


def task_assemble(bundle, output_root, wedge: int) -> int:
    """Lighting root layer (USD volumes over the point cache) and previews of one wedge."""
    from .export_volumes import write_layers

    b, manifest = _load_bundle(bundle)
    cfg, name = _wedge_config(b, manifest, int(wedge))
    out = Path(output_root) / name
    if not (out / "states" / "meta.json").exists():
        raise BundleError(f"wedge {wedge}: {out} has no simulation outputs (states/meta.json)")
    paths = write_layers(out)
    for k, p in paths.items():
        print(f"openjd_status: {k} layer {p}", flush=True)
    preview = _find_callable(["wick.pipeline.preview:preview_shot"])
    try:
        if preview is None:
            raise ImportError("wick.pipeline.preview")
        res = preview(out)
        print(f"openjd_status: previews in {out / 'preview'} ({len(res.get('frames', {}))} frames)", flush=True)
    except ImportError as e:  # the optional preview extras (matplotlib, imageio) are missing
        print(f"openjd_status: previews skipped ({e}; pip install 'wick[preview]')", flush=True)
    print_progress(100.0, "assembled")
    return 0


def _find_callable(candidates: Sequence[str]) -> Optional[Callable]:
    import importlib

    for c in candidates:
        mod, _, attr = c.partition(":")
        try:
            m = importlib.import_module(mod)
        except ImportError:
            continue
        fn = getattr(m, attr, None)
        if callable(fn):
            return fn
    return None


# ======================================================================================
# CLI
# ======================================================================================
def _cmd_bundle(args) -> int:
    try:
        out = write_bundle(args.shot, args.output, args.wedge or [], zip_mode=args.zip, chunk=args.chunk,
                           base_set=args.set or [], wick_command=args.wick_command,
                           output_root=args.output_root)
    except BundleError as e:
        print(f"wick farm bundle: error: {e}", file=sys.stderr)
        return 2
    m = json.loads((out / "bundle.json").read_text())
    print(f"wrote OpenJD bundle {out} ({len(m['wedges'])} wedge(s), tasks {m['tasks']})")
    print(f"  run locally: openjd run {out / 'template.yaml'} --step Assemble --run-dependencies "
          f"-p file://{out / 'openjd_parameters.json'}")
    return 0


def _cmd_task(args) -> int:
    try:
        if args.task == "simulate":
            return task_simulate(args.bundle, args.output_root, args.wedge, device=args.device)
        if args.task == "export-volumes":
            return task_export_volumes(args.bundle, args.output_root, args.wedge, args.frames)
        return task_assemble(args.bundle, args.output_root, args.wedge)
    except BundleError as e:
        print(f"wick farm task: error: {e}", file=sys.stderr)
        return 2


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``farm`` (``bundle``, ``task``) to the ``wick`` CLI's subparsers.

    Each leaf parser sets ``func`` (``args.func(args) -> exit code``).
    """
    farm = subparsers.add_parser("farm", help="render-farm job bundles (Open Job Description) and farm tasks")
    sub = farm.add_subparsers(dest="farm_command", metavar="{bundle,task}")
    sub.required = True

    b = sub.add_parser("bundle", help="write an OpenJD job bundle for a shot, with optional wedges")
    b.add_argument("shot", help="shot YAML")
    b.add_argument("-o", "--output", required=True, help="bundle folder to write")
    b.add_argument("--wedge", action="append", metavar="KEY=V1,V2,...",
                   help="sweep a config key over values (repeat for more keys: Cartesian product)")
    b.add_argument("--zip", action="store_true", help="zip the --wedge lists instead of the product (equal lengths)")
    b.add_argument("--chunk", type=int, default=10, help=f"frames per ExportVolumes task (1-{MAX_CHUNK}, default 10)")
    b.add_argument("--set", action="append", metavar="KEY=VALUE", help="override applied to every wedge")
    b.add_argument("--wick-command", default="wick", help="default of the WickCommand job parameter")
    b.add_argument("--output-root", default=None, help="default of the OutputRoot job parameter (default BUNDLE/output)")
    b.set_defaults(func=_cmd_bundle)

    t = sub.add_parser("task", help="run one task of a bundle (what the job template calls)")
    t.add_argument("task", choices=["simulate", "export-volumes", "assemble"])
    t.add_argument("--bundle", required=True, help="the job bundle folder")
    t.add_argument("--output-root", required=True, help="root of the wedge output folders")
    t.add_argument("--wedge", type=int, required=True, help="wedge index")
    t.add_argument("--frames", default=None, help="frame chunk, e.g. 1001-1010 (export-volumes)")
    t.add_argument("--device", default=None, help="override the Warp device (simulate)")
    t.set_defaults(func=_cmd_task)
    return farm


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``python -m wick.pipeline.farm bundle ...`` (same as ``wick farm bundle ...``)."""
    parser = argparse.ArgumentParser(prog="wick")
    subs = parser.add_subparsers(dest="command")
    farm = register(subs)
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] != "farm":
        argv = ["farm"] + argv
    args = parser.parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
