"""Data-dependent loops and branches of the cloth step without a host round trip.

A substep may contain a loop whose trip count depends on device results (the fail-safe's
"while a collision remains") or a block that only matters when the device found something
(wet bonds). Reading a flag back to decide would stall the GPU and forbid recording the
substep in a CUDA graph, so both are written against a device flag (int32[1]):

* while recording a graph (CUDA with conditional nodes, CUDA 12.4+, or Warp's CPU capture):
  `wp.capture_while` / `wp.capture_if` put a conditional node in the graph, and the GPU
  itself decides how often the body runs;
* otherwise (eager launches on CPU or CUDA, or CUDA capture without conditional nodes): the
  body runs a fixed number of times (`max_passes`, once for a branch) and every kernel of the
  body returns at once when the flag is 0, so the result is the same as the conditional one.

Either way the body must keep the flag up to date itself and its kernels must early-exit on
flag[0] == 0. Nothing here reads the device.
"""

from __future__ import annotations

import warp as wp

BLOCK_DIMS = (64, 128)
"""Block sizes other than Warp's 256 that the cloth's node, constraint and edge launches may
use (ClothParams.node_block_dim, CollisionParams.edge_block_dim). Each module launching them
exposes this tuple as its LAUNCH_BLOCK_DIMS, so `wick bench --precompile-cuda` builds those
variants too."""


def check_block_dim(value: int, key: str) -> int:
    """`value` as a block size of BLOCK_DIMS or 256; ValueError naming the config `key` else."""
    v = int(value)
    if v not in (256,) + BLOCK_DIMS:
        raise ValueError(f"{key} must be one of {', '.join(str(b) for b in BLOCK_DIMS + (256,))}, got {value}")
    return v


def conditional_nodes(device) -> bool:
    """True when `device` is recording a graph that can hold conditional nodes."""
    device = wp.get_device(device)
    if not device.is_capturing:
        return False
    return bool(device.is_cpu or wp.is_conditional_graph_supported())


def run_while(flag: wp.array, body, max_passes: int, **kwargs):
    """`while flag[0] != 0: body(**kwargs)`, at most `max_passes` times (the body must clear
    the flag by then); no host read."""
    if conditional_nodes(flag.device):
        wp.capture_while(flag, body, **kwargs)
    else:
        for _ in range(int(max_passes)):
            body(**kwargs)


def run_if(flag: wp.array, body, **kwargs):
    """`if flag[0] != 0: body(**kwargs)`; no host read."""
    if conditional_nodes(flag.device):
        wp.capture_if(flag, on_true=body, **kwargs)
    else:
        body(**kwargs)
