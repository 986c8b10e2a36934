"""Device -> host copies of a frame's output through preallocated pinned buffers.

`Simulation.frame_state` copies every output array of a frame to the host (liquid
particles, cloth nodes and normals, collider points, pore particles). Copied one by one with
`wp.array.numpy()`, each copy allocates a pageable host array, copies the whole capacity and
waits for the device: about twenty waits per frame, and pageable copies run at a fraction
of the bus. `HostStaging.fetch` instead queues every copy of one solver part into page-locked
(pinned) host buffers allocated on first use, only the elements asked for, then waits once
and hands back numpy copies of its own (the output thread writes them while the next frame
simulates; the buffers are reused by the next fetch). On the CPU device the arrays already
live on the host: fetch returns copies of their first elements.
"""

from __future__ import annotations

import numpy as np
import warp as wp

__all__ = ["HostStaging", "PendingCopies"]


class HostStaging:
    """Pinned host buffers of one solver part, one per output name (allocated on first use,
    grown when an array outgrows its buffer; never inside a substep)."""

    def __init__(self, device=None):
        self.device = wp.get_device(device)
        self._bufs: dict[str, wp.array] = {}
        """Pinned host buffer of each output name, the dtype of its device array."""

    def _buffer(self, name: str, a: wp.array) -> wp.array:
        b = self._bufs.get(name)
        if b is None or b.dtype != a.dtype or b.shape[0] < a.shape[0]:
            b = wp.empty(a.shape[0], dtype=a.dtype, device="cpu", pinned=True)
            self._bufs[name] = b
        return b

    def fetch(self, arrays: dict) -> dict:
        """name -> (1-D device array, count) to name -> numpy copy of its first `count`
        elements (shape [count] or [count, width] for vector dtypes). One wait on the device
        for all of them."""
        return self.queue(arrays).collect()

    def queue(self, arrays: dict) -> "PendingCopies":
        """`fetch` in two halves: the copies queued now on the device's current stream, behind
        everything queued before (nothing waits); `PendingCopies.collect` waits for them alone
        (a CUDA event, not the device: work queued after them, the next frame's substeps, goes
        on) and hands back the numpy copies. The buffers are reused by the next `queue`, so
        collect before queueing again. On the CPU the copies are taken now."""
        if not self.device.is_cuda:
            return PendingCopies({k: a.numpy()[: int(n)].copy() for k, (a, n) in arrays.items()})
        staged = {}
        for k, (a, n) in arrays.items():
            n = int(min(int(n), a.shape[0]))
            b = self._buffer(k, a)
            if n > 0:
                wp.copy(b, a, count=n)  # to pinned memory: queued, no wait
            staged[k] = (b, n)
        return PendingCopies(staged, wp.record_event())


class PendingCopies:
    """Copies queued by `HostStaging.queue`: `collect` waits for them (their event) and returns
    name -> numpy copy."""

    def __init__(self, staged: dict, event=None):
        self._staged = staged
        self._event = event

    def wait(self):
        """Block until the copies are on the host (their event; at once on the CPU)."""
        if self._event is not None:
            wp.synchronize_event(self._event)

    def collect(self) -> dict:
        if self._event is None:  # (CPU: already numpy copies)
            return self._staged
        self.wait()
        return {k: np.array(b.numpy()[:n], copy=True) for k, (b, n) in self._staged.items()}
