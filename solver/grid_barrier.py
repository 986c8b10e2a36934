"""A grid-wide barrier for persistent CUDA kernels: many dependent passes in one launch.

The cloth's fixed-count loops (the 20 Jacobi iterations of PD, the strain-limiting passes)
are chains of small, latency-bound kernels over ~15k nodes: in a CUDA graph each pass costs
a launch of ~10 us, most of it the kernel's start and drain, not its work. A *persistent*
kernel runs all passes of such a loop in one launch: every block stays resident for the
whole loop, and the passes are separated by a barrier across the grid instead of by kernel
boundaries (the software grid barrier of Xiao & Feng 2010, "Inter-block GPU communication
via fast barrier synchronization"; CUDA's cooperative-groups `grid.sync()` is the same
pattern, which Warp does not expose).

`grid_sync(counter, fail, target)` is that barrier: each block's threads meet at
`__syncthreads()`; its first thread makes the block's writes visible device-wide
(`__threadfence()`), adds one to `counter[0]`, and waits until `counter[0]` reaches `target`
(= blocks x barriers passed so far), then fences again so that the block's later loads see
every other block's writes; the block's threads meet once more. Every block must be resident
at once, so persistent kernels launch at most one block of `BLOCK` threads per SM
(`persistent_blocks`), and each thread strides over the items of a pass.

Reliability: a barrier that waits more than `TIMEOUT_CYCLES` (about 2 s at 1.7 GHz: a block
that never became resident, e.g. on a GPU partitioned with other work) sets `fail[0]` and
gives up; every later barrier of any launch then returns at once, so the kernel ends instead of
hanging, and the frame's health check raises with the name of the switch that turns the
persistent loops off (solver/health.py). On the CPU, where Warp runs a launch's threads one
after another, a persistent launch has one thread, which does every pass in turn (the barrier
compiles to nothing there): the same arithmetic in the same order as one launch per pass.
"""

from __future__ import annotations

import warp as wp

BLOCK = 256
"""Threads per block of the persistent kernels [count]."""

TIMEOUT_CYCLES = 4_000_000_000
"""Clock cycles one barrier waits before it gives up and sets the failure word [count]."""

_SNIPPET = """
#if defined(__CUDA_ARCH__)
    __syncthreads();
    if (threadIdx.x == 0) {
        volatile int* arrived = (volatile int*)counter.data;
        volatile int* failed = (volatile int*)fail.data;
        __threadfence();
        atomicAdd((int*)counter.data, 1);
        long long t0 = clock64();
        while (*arrived < target) {
            if (*failed != 0) break;
            if (clock64() - t0 > %dLL) { *failed = 1; break; }
        }
        __threadfence();
    }
    __syncthreads();
#endif
""" % TIMEOUT_CYCLES


@wp.func_native(_SNIPPET)
def grid_sync(counter: wp.array(dtype=wp.int32), fail: wp.array(dtype=wp.int32), target: int):
    """Barrier across every block of the launch (module docstring); `counter[0]` must be 0 at
    the launch and `target` = number of blocks x (barriers passed, this one included)."""
    ...


def persistent_blocks(device) -> int:
    """Blocks of a persistent launch on `device`: one per SM, so that all are resident; 1 on
    the CPU [count]."""
    d = wp.get_device(device)
    if not d.is_cuda:
        return 1
    return max(1, int(getattr(d, "sm_count", 0) or 1))


class GridBarrier:
    """The counter and the sticky failure word of the persistent kernels of one solver."""

    def __init__(self, device):
        self.device = wp.get_device(device)
        self.blocks = persistent_blocks(self.device)
        """Blocks of every persistent launch (one per SM) [count]."""
        self.threads = self.blocks * BLOCK if self.device.is_cuda else 1
        """Threads of every persistent launch [count]: on the CPU one, which runs every pass
        in turn (Warp's CPU launches run their threads one after another, so a barrier there
        would never be met; with one thread it is not needed)."""
        self.counter = wp.zeros(1, dtype=wp.int32, device=self.device)
        """Arrivals at the barriers of the current launch [count], shape [1], int32 (zeroed before each)."""
        self.fail = wp.zeros(1, dtype=wp.int32, device=self.device)
        """1 once a barrier timed out (sticky; read by the health check) [-], shape [1], int32."""

    def arm(self):
        """Zero the arrival counter (before each persistent launch; a memset, capturable)."""
        self.counter.zero_()
