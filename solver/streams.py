"""Forks of the substep's launch chain onto a second CUDA stream (the GPU speed switches
`liquid.concurrent_lists` and `collision.concurrent_contacts`, docs/architecture.md).

Inside a CUDA graph capture the fork and the join are graph edges: the side stream waits on
the capturing stream (it joins the capture), and the capturing stream waits on the side
stream before the next kernel that reads what the side wrote. The side streams are made at
construction, never in the step."""

from __future__ import annotations

import warp as wp

__all__ = ["side_stream", "run_beside", "no_join"]


def side_stream(device, enabled: bool):
    """A second stream on a CUDA device when `enabled`, else None (CPU: no streams)."""
    device = wp.get_device(device)
    return wp.Stream(device) if (enabled and device.is_cuda) else None


def no_join():
    """The join of work that ran at once (or not at all): nothing to wait for."""
    return None


def run_beside(side, device, work):
    """Run `work()` (launches) on stream `side`, beside the device's current stream, and return
    the join: call it before anything that reads what `work` wrote. With side None, `work()`
    runs at once on the current stream and the join does nothing."""
    if side is None:
        work()
        return no_join
    main = wp.get_stream(device)
    side.wait_stream(main)  # fork: the side sees everything issued so far
    with wp.ScopedStream(side, sync_enter=False):
        work()
    return lambda: main.wait_stream(side)
