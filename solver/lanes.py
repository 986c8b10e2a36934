"""Sums across the lanes of a node: several threads share one node's gather (CUDA warp shuffles).

A gather over a cloth node's incident constraints (the PD's global step, the strain
limiter's pass) is a chain of ~6-18 dependent loads in one thread, and ~15k nodes are only
~460 warps: the launch is as long as one thread's chain. With `lanes` threads per node
(consecutive threads of one warp, lanes a power of two up to 32) each thread gathers every
lanes-th incident item, and `lane_sum_*` adds the lanes' partial sums by an xor butterfly of
warp shuffles (`__shfl_xor_sync`): every lane gets the same bits (IEEE addition commutes), in a
fixed order, so the result is deterministic run to run. On the CPU, where Warp runs a launch's
threads one after another, the callers launch one lane per node and the sums return their
argument: the one-thread gather, bit for bit.

Every thread of a warp must reach a lane sum (no early return before it), so the launches
cover whole warps (`laned_dim`).
"""

from __future__ import annotations

import warp as wp

_SUM_VEC3 = """
#if defined(__CUDA_ARCH__)
    wp::vec_t<3, wp::float32> r = v;
    for (int o = 1; o < lanes; o <<= 1) {
        r.c[0] += __shfl_xor_sync(0xffffffffu, r.c[0], o);
        r.c[1] += __shfl_xor_sync(0xffffffffu, r.c[1], o);
        r.c[2] += __shfl_xor_sync(0xffffffffu, r.c[2], o);
    }
    return r;
#else
    return v;
#endif
"""

_SUM_FLOAT = """
#if defined(__CUDA_ARCH__)
    float r = v;
    for (int o = 1; o < lanes; o <<= 1) {
        r += __shfl_xor_sync(0xffffffffu, r, o);
    }
    return r;
#else
    return v;
#endif
"""


_SUM_F64 = """
#if defined(__CUDA_ARCH__)
    double r = v;
    for (int o = 1; o < lanes; o <<= 1) {
        r += __shfl_xor_sync(0xffffffffu, r, o);
    }
    return r;
#else
    return v;
#endif
"""


@wp.func_native(_SUM_F64)
def lane_sum_f64(v: wp.float64, lanes: int) -> wp.float64:
    """Sum of v over the `lanes` consecutive lanes of this thread's item (module docstring)."""
    ...


@wp.func_native(_SUM_VEC3)
def lane_sum_vec3(v: wp.vec3, lanes: int) -> wp.vec3:
    """Sum of v over the `lanes` consecutive lanes of this thread's node (module docstring)."""
    ...


@wp.func_native(_SUM_FLOAT)
def lane_sum_float(v: float, lanes: int) -> float:
    """Sum of v over the `lanes` consecutive lanes of this thread's node (module docstring)."""
    ...


_SUM_INT = """
#if defined(__CUDA_ARCH__)
    int r = v;
    for (int o = 1; o < lanes; o <<= 1) {
        r += __shfl_xor_sync(0xffffffffu, r, o);
    }
    return r;
#else
    return v;
#endif
"""

_SCAN_INT = """
#if defined(__CUDA_ARCH__)
    int r = v;
    const int lane = threadIdx.x & (lanes - 1);
    for (int o = 1; o < lanes; o <<= 1) {
        const int t = __shfl_up_sync(0xffffffffu, r, o, lanes);
        if (lane >= o) r += t;
    }
    return r - v;
#else
    return 0;
#endif
"""


@wp.func_native(_SUM_INT)
def lane_sum_int(v: int, lanes: int) -> int:
    """Sum of v over the `lanes` consecutive lanes of this thread's item (module docstring)."""
    ...


@wp.func_native(_SCAN_INT)
def lane_scan_exclusive_int(v: int, lanes: int) -> int:
    """Sum of v over the lanes of this thread's item before this one (lane 0: 0): an exclusive
    scan by warp shuffles up (`__shfl_up_sync` over segments of `lanes`). The item's lanes must
    be consecutive threads starting at a multiple of `lanes` within the warp (`laned_dim`
    launches, block sizes a multiple of 32); on the CPU (one lane) 0."""
    ...


ALLOWED = (1, 2, 4, 8, 16, 32)
"""Lanes per item a laned launch may use [count]."""

AUTO_THREADS_PER_SM = 4096
"""`auto` lanes: the most lanes (up to the caller's) whose launch has at most this many
threads per SM of the GPU, two full waves of an SM's 2048 resident threads [count]. Measured
on an H100 (132 SMs; docs/performance.md, sixteenth session): the liquid's pressure
iterations with 4 lanes were 2.6 ms per frame faster in fig1_full (capacity 120,000: 3.6
threads per SM-slot of 4096 x 132), and slower at 1 M and 4 M particles (+7 % and +12 % per
frame), where one lane already fills the GPU; the cloth's gathers with 8 lanes were faster
at 14,641 and 18,225 nodes."""


def device_lanes(lanes, device, key: str = "cloth_solver.gather_lanes", count: int = 0, most: int = 8) -> int:
    """Lanes per item on `device` for a launch over `count` items: `lanes` on a CUDA device
    ("auto": the most of `most`, `most` / 2, ..., 1 that keeps count x lanes within
    AUTO_THREADS_PER_SM per SM), 1 on the CPU (ValueError naming the config `key` for a count
    that is not a power of two up to 32)."""
    d = wp.get_device(device)
    if lanes == "auto":
        if not d.is_cuda:
            return 1
        return auto_lanes(count, int(getattr(d, "sm_count", 0) or 1), most)
    lanes = int(lanes)
    if lanes not in ALLOWED:
        raise ValueError(f"{key} must be one of {ALLOWED} or auto, got {lanes}")
    return lanes if d.is_cuda else 1


def auto_lanes(count: int, sm_count: int, most: int) -> int:
    """The `auto` rule: the most of most, most / 2, ..., 1 lanes with count x lanes <=
    AUTO_THREADS_PER_SM x sm_count [count]."""
    cap = AUTO_THREADS_PER_SM * max(1, int(sm_count))
    out = int(most)
    while out > 1 and int(count) * out > cap:
        out //= 2
    return out


def use_laned(lanes) -> bool:
    """Whether a setting runs the laned kernels: any count above 1, and `auto` (on the CPU the
    laned kernels with one lane, so that every CPU test runs them; on a GPU with the lanes
    device_lanes picks, 1 included)."""
    return lanes == "auto" or int(lanes) > 1


def laned_dim(count: int, lanes: int) -> int:
    """Threads of a launch with `lanes` threads per item over `count` items: whole warps of 32
    when lanes > 1 (every lane of a warp takes part in the shuffles) [count]."""
    n = int(count) * int(lanes)
    if lanes > 1:
        n = (n + 31) // 32 * 32
    return n
