"""The `wick` command line.

    wick run SHOT.yaml [--frames 1001-1048] [--device cpu|cuda] [--out DIR] [--set k=v ...]
    wick validate SHOT.yaml [--set k=v ...]
    wick info

Exit codes: 0 done, 2 bad input (config or asset; no traceback), 1 anything else.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import traceback

EXIT_OK, EXIT_ERROR, EXIT_BAD_INPUT = 0, 1, 2

# Subcommand modules that add themselves with register(subparsers) when present.
_PLUGINS = ("wick.pipeline.export_volumes", "wick.pipeline.preview", "wick.pipeline.farm", "wick.pipeline.bench")


def bad_input_types() -> tuple:
    from .config import ConfigError
    from .scene_builder import AssetInputError

    from .resources import ResourceError

    from wick.solver.build_options import BuildOptionsError

    types = [ConfigError, AssetInputError, ResourceError, BuildOptionsError]
    try:
        from wick.io.usd_in import AssetError

        types.append(AssetError)
    except Exception:
        pass
    return tuple(types)


def failure_types() -> tuple:
    """Run-time failures reported without a traceback (exit 1): blow-ups, unwritable outputs."""
    from wick.solver.health import SimulationBlowUp

    from .runner import OutputError

    return (SimulationBlowUp, OutputError)


def _add_common(p):
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set liquid.particle_radius=0.01 (repeatable)")


def _cmd_validate(args) -> int:
    from .config import load_config
    from .scene_builder import build_scene

    cfg = load_config(args.shot, args.overrides)
    scene = build_scene(cfg)
    print(f"{args.shot}: OK — shot '{cfg.shot.name}', frames {cfg.shot.frame_start}-{cfg.shot.frame_end} "
          f"at {cfg.shot.fps:g} fps x {cfg.shot.substeps} substeps, {len(scene.sources)} source(s), "
          f"{len(scene.colliders)} collider(s), {len(scene.cloths)} cloth(s)")
    return EXIT_OK


def _cmd_run(args) -> int:
    from .config import load_config
    from .runner import parse_frames, run_shot

    cfg = load_config(args.shot, args.overrides)
    frames = parse_frames(args.frames, cfg)
    res = run_shot(cfg, out_dir=args.out, frames=frames, device=args.device, force=args.force,
                   resume=getattr(args, "resume", False), progress=not args.quiet)
    led = res.ledger
    print(f"wick: shot '{cfg.shot.name}' {res.status} on {res.device}")
    if res.frames_written:
        print(f"  frames      {len(res.frames_written)} ({min(res.frames_written)}-{max(res.frames_written)})")
    if res.frames_skipped:
        print(f"  skipped     {len(res.frames_skipped)} frames already complete (--force recomputes)")
    if res.resumed_from is not None:
        print(f"  resumed     after checkpoint frame {res.resumed_from}")
    if res.status == "resumable":
        print(f"  status      resumable: checkpoint {res.checkpoint}; re-run with --resume")
    print(f"  particles   {res.particles}")
    print(f"  ms/frame    {res.ms_per_frame:.1f} (wall {res.wall_s:.1f} s)")
    if led:
        inj = led.get("injected", 0.0)
        print(f"  liquid mass in {inj:.6g} kg, now free {led.get('free', 0.0):.6g} kg, absorbed "
              f"{led.get('absorbed', 0.0):.6g} kg, in flight {led.get('in_flight', 0.0):.6g} kg, "
              f"removed {led.get('killed', 0.0):.6g} kg (ledger error {led.get('rel_error', 0.0):.2e})")
    print(f"  outputs     {res.out_dir.resolve()}")
    if res.root_usd:
        print(f"  USD root    {res.root_usd.resolve()}")
    lighting = res.out_dir / f"{cfg.shot.name}_lighting.usd"
    if lighting.exists():
        print(f"  lighting    {lighting.resolve()}  (cache + VDB volumes; open this in the DCC)")
    if (res.out_dir / "vdb").is_dir():
        print(f"  volumes     {(res.out_dir / 'vdb').resolve()}")
    return EXIT_OK


def _cmd_info(args) -> int:
    import numpy
    import warp as wp

    quiet_warp()
    wp.init()
    print(f"wick       {_version()}")
    print(f"python     {sys.version.split()[0]}")
    print(f"warp       {wp.__version__}")
    print(f"numpy      {numpy.__version__}")
    try:
        from pxr import Usd

        print(f"usd        {'.'.join(map(str, Usd.GetVersion()))}")
    except Exception as e:  # pragma: no cover
        print(f"usd        not available ({e})")
    try:
        from wick.io.vdb_out import openvdb_module

        vdb = openvdb_module()
        print(f"openvdb    {'.'.join(map(str, getattr(vdb, 'LIBRARY_VERSION', ('?',))))} ({vdb.__name__})")
    except Exception:
        try:
            try:
                import openvdb as vdb  # noqa
            except ImportError:
                import pyopenvdb as vdb  # noqa
            print(f"openvdb    {'.'.join(map(str, getattr(vdb, 'LIBRARY_VERSION', ('?',))))} ({vdb.__name__})")
        except ImportError:
            print("openvdb    not installed (apt-get install python3-openvdb)")
    print("devices:")
    for d in wp.get_devices():
        extra = ""
        if d.is_cuda:
            extra = f" {d.name}, {d.total_memory / 2**30:.1f} GiB, sm_{d.arch}"
        print(f"  {d.alias}{extra}")
    return EXIT_OK


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("wick")
    except Exception:
        return "dev"


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="wick", description="Liquid soaking into cloth, for VFX shots.")
    ap.add_argument("--version", action="version", version=f"wick {_version()}")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="simulate a shot and write its caches")
    p.add_argument("shot", help="shot config (YAML)")
    p.add_argument("--frames", help="frames to write, e.g. 1001-1048 (default: the shot's range)")
    p.add_argument("--device", choices=["auto", "cpu", "cuda"], help="override shot.device")
    p.add_argument("--out", help="output folder (default: output.dir or out/<shot>)")
    p.add_argument("--force", action="store_true", help="overwrite outputs of a different config / recompute frames")
    p.add_argument("--resume", action="store_true",
                   help="continue from the newest valid checkpoint in the output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_common(p)
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("validate", help="check a shot config and its assets without simulating")
    p.add_argument("shot")
    _add_common(p)
    p.set_defaults(func=_cmd_validate)

    p = sub.add_parser("info", help="devices and library versions")
    p.set_defaults(func=_cmd_info)

    for mod in _PLUGINS:
        try:
            m = importlib.import_module(mod)
        except ImportError as e:
            if e.name and e.name.startswith("wick.pipeline"):
                continue
            raise
        if hasattr(m, "register"):
            m.register(sub)
    return ap


def quiet_warp():
    """Keep Warp's init banner and module-load lines off stdout (they would mix with our output)."""
    import logging

    import warp as wp

    wp.config.log_level = logging.WARNING
    if hasattr(wp.config, "quiet"):
        wp.config.quiet = True


def main(argv=None) -> int:
    quiet_warp()
    ap = build_parser()
    args = ap.parse_args(argv)
    bad = bad_input_types()
    try:
        from wick.solver.build_options import fast_math_groups, lean_launch

        fast_math_groups(), lean_launch()  # the environment's build settings, before any work
        return int(args.func(args) or 0)
    except bad as e:
        print(f"wick: error: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("wick: interrupted", file=sys.stderr)
        return EXIT_ERROR
    except failure_types() as e:  # blow-up, full disk: a clear message, no traceback (exit 1)
        print(f"wick: failed: {e}", file=sys.stderr)
        return EXIT_ERROR
    except SystemExit:
        raise
    except Exception as e:
        traceback.print_exc(file=sys.stderr)
        print(f"wick: failed: {type(e).__name__}: {e}", file=sys.stderr)
        return EXIT_ERROR


if __name__ == "__main__":
    sys.exit(main())
