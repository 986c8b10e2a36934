"""Maxima over all particles without one contended word.

A kernel in which every thread does `wp.atomic_max(out, 0, value)` serialises its threads
on that one address (a float atomic max is a compare-and-swap loop on the GPU). Instead
thread i updates word `slot(i)` of SLOTS words (neighbouring threads of a warp hit different
words), and the readers take the largest of the SLOTS words (`slots_max`, on the device;
`slots_max_np` on the host). The sums and maxima of the DFSPH residuals use the same words
(dfsph_bender2017.ERR_SLOTS)."""

from __future__ import annotations

import numpy as np
import warp as wp

SLOTS = wp.constant(32)
"""Words of a spread maximum [count]; a power of two."""


@wp.func
def slot(i: int):
    """The word of thread i: i mod SLOTS."""
    return i & (SLOTS - 1)


@wp.func
def slots_max(a: wp.array(dtype=wp.float32), start: int):
    """Largest of a[start : start + SLOTS] (a's words from `start` on: the spread words are
    the last SLOTS of the array). The loop bound is read from the array's shape, not the
    constant: with a constant trip count the CUDA compiler unrolls the loop and holds all
    SLOTS loads in registers (share_motion went from 32 to 94 registers per thread)."""
    m = a[start]
    for k in range(start + 1, a.shape[0]):
        m = wp.max(m, a[k])
    return m


def slots_max_np(a: np.ndarray, start: int = 0) -> float:
    """Largest of a[start : start + SLOTS] (host)."""
    return float(np.max(np.asarray(a)[start:start + int(SLOTS)]))
