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
