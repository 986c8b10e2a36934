"""Per-stage GPU timing without host synchronisation inside a frame.

Solvers call ``profiler.mark("stage")`` at the *end* of each stage when a profiler is set
(``self.profiler is None`` costs nothing). On CUDA a mark records a pre-allocated timing
event on the stream (no host sync, no allocation after the first frame); on the CPU it reads
``time.perf_counter`` (CPU launches are synchronous). ``end_frame()`` synchronises once and
returns milliseconds per stage summed over the frame.
"""

from __future__ import annotations

import time
from collections import defaultdict

import warp as wp

wp.set_module_options({"enable_backward": False})  # forward-only kernels (compile time)


class StageProfiler:
    def __init__(self, device):
        self.device = wp.get_device(device)
        self.is_cuda = self.device.is_cuda
        self._pool: list = []
        """Reusable timing events (CUDA), grown on the first profiled frame only."""
        self._marks: list = []
        """(stage name, event index or host time) in order of recording this frame."""
        self._t0 = None

    def _event(self, k: int):
        while len(self._pool) <= k:
            self._pool.append(wp.Event(self.device, enable_timing=True))
        return self._pool[k]

    def begin_frame(self):
        self._marks.clear()
        if self.is_cuda:
            wp.record_event(self._event(0))
            self._marks.append(("<start>", 0))
        else:
            self._marks.append(("<start>", time.perf_counter()))

    def mark(self, name: str):
        if not self._marks:
            self.begin_frame()
        if self.is_cuda:
            k = len(self._marks)
            wp.record_event(self._event(k))
            self._marks.append((name, k))
        else:
            self._marks.append((name, time.perf_counter()))

    def end_frame(self) -> dict:
        """{stage: ms} summed over the frame (one host synchronisation)."""
        out = defaultdict(float)
        if len(self._marks) < 2:
            self._marks.clear()
            return {}
        if self.is_cuda:
            wp.synchronize_device(self.device)
            for (_, a), (name, b) in zip(self._marks[:-1], self._marks[1:]):
                out[name] += wp.get_event_elapsed_time(self._pool[a], self._pool[b], synchronize=False)
        else:
            for (_, a), (name, b) in zip(self._marks[:-1], self._marks[1:]):
                out[name] += 1000.0 * (b - a)
        self._marks.clear()
        return dict(out)


@wp.kernel
def _accumulate_solve_stats(residual: wp.array(dtype=wp.float32), iterations: wp.array(dtype=wp.int32),
                            acc: wp.array(dtype=wp.float64)):
    """One thread: acc += this substep's solver statistics (see SolveStatsAccumulator)."""
    acc[0] = acc[0] + wp.float64(residual[2])
    acc[1] = wp.max(acc[1], wp.float64(residual[2]))
    acc[2] = acc[2] + wp.float64(residual[0])
    acc[3] = wp.max(acc[3], wp.float64(residual[0]))
    acc[4] = acc[4] + wp.float64(iterations[0])
    acc[5] = acc[5] + wp.float64(iterations[1])
    acc[6] = acc[6] + wp.float64(1.0)
    acc[7] = wp.max(acc[7], wp.float64(residual[3]))


class SolveStatsAccumulator:
    """DFSPH statistics of *every* substep, kept on the device (one tiny launch per substep,
    no host read until `read()`): average density error (mean and largest over the substeps),
    divergence error, iteration counts. Register `record` in `Simulation.substep_hooks`."""

    def __init__(self, liquid):
        self.liquid = liquid
        self.acc = wp.zeros(8, dtype=wp.float64, device=liquid.device)
        """[sum, max of the density error; sum, max of the divergence error; sum of the
        divergence, density iterations; substeps; max single-particle density error] (float64[8])."""

    def record(self):
        wp.launch(_accumulate_solve_stats, dim=1, device=self.liquid.device,
                  inputs=[self.liquid.solve_residual, self.liquid.solve_iterations, self.acc])

    def read(self) -> dict:
        a = self.acc.numpy()
        n = max(a[6], 1.0)
        return {"substeps": int(a[6]), "density_error_mean": a[0] / n, "density_error_max": a[1],
                "divergence_error_mean": a[2] / n, "divergence_error_max": a[3],
                "divergence_iterations_mean": a[4] / n, "density_iterations_mean": a[5] / n,
                "density_error_particle_max": a[7]}
