"""The mass ledger's device sums (solver/coupling/ledger.py, `DeviceLedger`) against float64
host sums of the same arrays, and their fixed order (the same bits every time)."""

import os

import numpy as np
import warp as wp

from wick.solver.coupling import ledger as L

DEVICE = os.environ.get("WICK_TEST_DEVICE", "cpu")


class _Liquid:
    def __init__(self, mass, age, count, emitted, killed):
        d = DEVICE
        self.mass = wp.array(mass, dtype=wp.float32, device=d)
        self.drip_age = wp.array(age, dtype=wp.float32, device=d)
        self.count = wp.array([count], dtype=wp.int32, device=d)
        self.emitted_mass = wp.array([emitted], dtype=wp.float64, device=d)
        self.killed_mass = wp.array([killed], dtype=wp.float64, device=d)


def test_device_ledger_sums_match_the_host_sums():
    rng = np.random.default_rng(7)
    C, n = 5000, 4321  # capacity beyond the count: the slots past it are not counted
    mass = rng.uniform(1e-6, 2e-3, C).astype(np.float32)
    mass[n:] = 1.0  # garbage past the count
    age = np.where(rng.random(C) < 0.3, rng.uniform(0.0, 0.1, C), -1.0).astype(np.float32)
    nodes = rng.uniform(0.0, 1e-3, 3001)
    pend = rng.uniform(0.0, 1e-5, 777)
    liq = _Liquid(mass, age, n, 12.5, 0.25)
    dl = L.DeviceLedger(DEVICE)
    nm = wp.array(nodes, dtype=wp.float64, device=DEVICE)
    pd = wp.array(pend, dtype=wp.float64, device=DEVICE)
    emitted, free, flight, absorbed, killed = dl.read(liq, nm, pd)
    m = mass[:n].astype(np.float64)
    drip = age[:n] >= 0.0
    assert emitted == 12.5 and killed == 0.25
    assert abs(free - m[~drip].sum()) <= 1e-13 * m.sum()
    assert abs(flight - m[drip].sum()) <= 1e-13 * m.sum()
    assert abs(absorbed - (nodes.sum() + pend.sum())) <= 1e-13 * nodes.sum()
    assert flight > 0.0 and free > 0.0
    # the same bits on every read (no atomics: a fixed order)
    assert dl.read(liq, nm, pd) == (emitted, free, flight, absorbed, killed)
    # without a cloth
    e2, f2, fl2, a2, k2 = dl.read(liq)
    assert (e2, f2, fl2, a2, k2) == (emitted, free, flight, 0.0, killed)
    # an empty liquid
    liq0 = _Liquid(mass, age, 0, 0.0, 0.0)
    assert dl.read(liq0, nm, pd)[1:3] == (0.0, 0.0)
