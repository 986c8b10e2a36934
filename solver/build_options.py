"""Compile options of the solver's Warp modules (one place for all of them).

Every solver module is forward-only (`enable_backward` off: no adjoint kernels, half the
compile time). CUDA builds use fast math (NVRTC's --use_fast_math: division, reciprocal and
square root by the hardware's approximations, about 2 ulp, and denormals flushed to zero)
in the module groups that the environment variable ``WICK_FAST_MATH`` names, read once at
import: a comma-separated list of ``sph`` (DFSPH, neighbour search, sources, boundary),
``coupling`` (pore particles, porous flow, added mass), ``cloth`` (PD, strain limiting, wet
adhesion), ``ccd`` (cloth and liquid-cloth collisions, colliders, the self-intersection
count), ``all`` (the default when the variable is unset) or ``none``. Warp's CPU builds ignore
the option: CPU runs are the same either way.

``WICK_LEAN_LAUNCH`` (default on, ``0`` off) compiles the CUDA kernels without Warp's
grid-stride loop (`lean_launch`).

Measured (docs/performance.md, tenth session): fig1_full 80.3 -> 73.8 ms per frame on an H100
and 80.3 -> 72.7 ms on an H200, each DFSPH iteration 17-19 % cheaper in both Table 2 scenes;
what it changes in the results is float rounding (docs/reliability.md, "Fast math on the GPU"). The fast kernels
are other binaries (other module hashes): a precompiled kernel cache must be built with the
setting of the run that loads it.
"""

from __future__ import annotations

import os

GROUPS = ("sph", "coupling", "cloth", "ccd")
"""Module groups `WICK_FAST_MATH` can name."""


class BuildOptionsError(ValueError):
    """A build setting in the environment (`WICK_FAST_MATH`, `WICK_LEAN_LAUNCH`) that is not
    understood; the message names the variable (bad input: `wick` exits with code 2)."""


DEFAULT = "all"
"""`WICK_FAST_MATH` when unset."""


def fast_math_groups() -> frozenset:
    """The groups `WICK_FAST_MATH` turns CUDA fast math on for (BuildOptionsError naming the
    variable for an unknown group)."""
    raw = os.environ.get("WICK_FAST_MATH", DEFAULT).strip().lower()
    names = {s.strip() for s in raw.split(",") if s.strip()}
    if not names or names <= {"none", "off"}:
        return frozenset()
    if "all" in names:
        return frozenset(GROUPS)
    bad = sorted(names - set(GROUPS))
    if bad:
        raise BuildOptionsError(f"WICK_FAST_MATH={raw!r}: unknown group(s) {bad}; use a comma-separated list of "
                         f"{', '.join(GROUPS)}, or all, or none")
    return frozenset(names)


def lean_launch() -> bool:
    """`WICK_LEAN_LAUNCH` (default on; `0` for Warp's grid-stride loop): the modules' CUDA
    kernels without Warp's grid-stride loop (the `default_grid_stride` module option off: one
    thread per index and an early return, fewer registers and instructions per thread; no
    launch of the solver caps its block count). Measured (docs/performance.md, eleventh
    session, H200): fig1_full 72.5 -> 70.0 ms per frame (cloth collisions -11 %, PD -5 %), the
    same results (CPU builds ignore the option)."""
    raw = os.environ.get("WICK_LEAN_LAUNCH", "1").strip().lower()
    if raw not in ("0", "1", "off", "on", "false", "true", ""):
        raise BuildOptionsError(f"WICK_LEAN_LAUNCH={raw!r}: use 1 or 0")
    return raw in ("1", "on", "true")


def module_options(group: str, **extra) -> dict:
    """Options for `wp.set_module_options` in a module of `group` (called by the module
    itself: Warp takes the module from the caller's frame)."""
    if group not in GROUPS:
        raise ValueError(f"unknown module group {group!r}")
    opts = {"enable_backward": False}
    if group in fast_math_groups():
        opts["fast_math"] = True
    if lean_launch():
        opts["default_grid_stride"] = False
    opts.update(extra)
    return opts
