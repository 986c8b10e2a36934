"""Compile options of the solver's Warp modules (one place for all of them).

Every solver module is forward-only (`enable_backward` off: no adjoint kernels, half the
compile time). `fast_math` (NVRTC's --use_fast_math on CUDA: approximate division, square
root and reciprocal, denormals flushed to zero; clang's -ffast-math on the CPU) is off unless
the environment variable ``WICK_FAST_MATH`` names the module's group, read once at import:
a comma-separated list of ``sph`` (DFSPH, neighbour search, sources, boundary), ``coupling``
(pore particles, porous flow, added mass), ``cloth`` (PD, strain limiting, wet adhesion),
``ccd`` (cloth and liquid-cloth collisions, colliders) or ``all``. It is a build choice for
benchmarks (docs/performance.md): the kernels are other binaries (other module hashes), so a
precompiled cache must be built with the same setting as the run that loads it.
"""

from __future__ import annotations

import os

GROUPS = ("sph", "coupling", "cloth", "ccd")
"""Module groups `WICK_FAST_MATH` can name."""


def fast_math_groups() -> frozenset:
    """The groups `WICK_FAST_MATH` turns fast math on for (ValueError for an unknown name)."""
    raw = os.environ.get("WICK_FAST_MATH", "").strip()
    names = {s.strip().lower() for s in raw.split(",") if s.strip()}
    if "all" in names:
        return frozenset(GROUPS)
    bad = sorted(names - set(GROUPS))
    if bad:
        raise ValueError(f"WICK_FAST_MATH: unknown group(s) {bad}; use a comma-separated list of "
                         f"{', '.join(GROUPS)} or all")
    return frozenset(names)


def module_options(group: str, **extra) -> dict:
    """Options for `wp.set_module_options` in a module of `group` (called by the module
    itself: Warp takes the module from the caller's frame)."""
    if group not in GROUPS:
        raise ValueError(f"unknown module group {group!r}")
    opts = {"enable_backward": False}
    if group in fast_math_groups():
        opts["fast_math"] = True
    opts.update(extra)
    return opts
