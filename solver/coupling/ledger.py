"""Mass ledger of the wet-cloth simulation (issue 4, item 9).

Every frame the coupler checks, in float64 (the sums on the device in a fixed order,
`DeviceLedger`; compared on the host),

    injected = free + in_flight + absorbed + killed

* injected  [kg]: mass brought in by liquid sources (``liquid.emitted_mass``) plus the liquid
  pre-loaded into the cloths (``ClothSpec.initial_saturation``) at build time;
* free      [kg]: liquid particles that never went through a cloth (``drip_age < 0``);
* in_flight [kg]: liquid particles emitted by a cloth (drips, ``drip_age >= 0``);
* absorbed  [kg]: liquid held in the cloth nodes (float64 master copy of ``node_liquid_mass``);
* killed    [kg]: liquid removed by the domain kill box (``liquid.killed_mass`` when present).

The relative error |injected - (free + in_flight + absorbed + killed)| / injected must stay
<= ``tolerance`` (1e-5); otherwise ``check`` raises ``RuntimeError("mass ledger drifted ...")``.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ..build_options import module_options

wp.set_module_options(module_options("coupling"))  # forward-only kernels; fast math per WICK_FAST_MATH

LEDGER_TOLERANCE = 1.0e-5
"""Allowed relative mass-ledger error [-] (issue 4, item 9)."""

LEDGER_KEYS = ("injected", "free", "in_flight", "absorbed", "killed", "error")


LEDGER_CHUNKS = 1024
"""Threads of the ledger's partial sums (`ledger_partial_sums`) [count]."""


@wp.kernel
def ledger_partial_sums(count: wp.array(dtype=wp.int32), mass: wp.array(dtype=wp.float32),
                        drip_age: wp.array(dtype=wp.float32), n_nodes: int, node_mass: wp.array(dtype=wp.float64),
                        n_pending: int, pending: wp.array(dtype=wp.float64), emitted: wp.array(dtype=wp.float64),
                        killed: wp.array(dtype=wp.float64), out: wp.array(dtype=wp.float64)):
    """The ledger's sums on the device, in a fixed order (no atomics: the same bits in every
    run and on every device count): thread c of LEDGER_CHUNKS adds, in float64, the elements
    c, c + LEDGER_CHUNKS, c + 2 LEDGER_CHUNKS, ... of the liquid's masses with drip_age < 0
    (free) into out[4 c], with drip_age >= 0 (in flight) into out[4 c + 1], of the nodes'
    liquid into out[4 c + 2] and of the pores' pending drops into out[4 c + 3] [kg];
    thread 0 also copies the emitted and killed totals to out[4 LEDGER_CHUNKS], out[4
    LEDGER_CHUNKS + 1]. The host adds the chunks (`DeviceLedger.read`): one read of 32.8 KB per
    frame instead of the whole mass, drip-age, node and pore arrays."""
    c = wp.tid()
    n = count[0]
    free = wp.float64(0.0)
    flight = wp.float64(0.0)
    i = c
    while i < n:
        m = wp.float64(mass[i])
        if drip_age[i] >= 0.0:
            flight += m
        else:
            free += m
        i += LEDGER_CHUNKS
    nodes = wp.float64(0.0)
    i = c
    while i < n_nodes:
        nodes += node_mass[i]
        i += LEDGER_CHUNKS
    drops = wp.float64(0.0)
    i = c
    while i < n_pending:
        drops += pending[i]
        i += LEDGER_CHUNKS
    out[4 * c] = free
    out[4 * c + 1] = flight
    out[4 * c + 2] = nodes
    out[4 * c + 3] = drops
    if c == 0:
        out[4 * LEDGER_CHUNKS] = emitted[0]
        out[4 * LEDGER_CHUNKS + 1] = killed[0]


class DeviceLedger:
    """The ledger's host read, once per frame: `ledger_partial_sums` then one copy of
    4 LEDGER_CHUNKS + 2 float64 words (no allocation after the first frame). The arrays are
    passed at each read: a checkpoint's load may re-bind them."""

    def __init__(self, device=None):
        self.device = wp.get_device(device)
        self._none = wp.zeros(1, dtype=wp.float64, device=self.device)
        self.sums = wp.zeros(4 * LEDGER_CHUNKS + 2, dtype=wp.float64, device=self.device)
        """Partial sums [kg]: (free, in flight, nodes, pending drops) per chunk, then the emitted
        and killed totals, float64[4 LEDGER_CHUNKS + 2]."""

    def read(self, liquid, node_mass=None, pending=None) -> tuple[float, float, float, float, float]:
        """(injected by the sources, free, in_flight, absorbed, killed) [kg], host float64, of
        `liquid` (its count, mass, drip_age, emitted_mass, killed_mass) and the cloth's node
        liquid and pending drops (float64 arrays, or None)."""
        self.launch(liquid, node_mass, pending)
        return self.finish(self.sums.numpy())

    def launch(self, liquid, node_mass=None, pending=None):
        """Queue the partial sums into `sums` (read them with `finish`)."""
        nm = node_mass if node_mass is not None else self._none
        pd = pending if pending is not None else self._none
        wp.launch(ledger_partial_sums, dim=LEDGER_CHUNKS,
                  inputs=[liquid.count, liquid.mass, liquid.drip_age, 0 if node_mass is None else int(nm.shape[0]),
                          nm, 0 if pending is None else int(pd.shape[0]), pd, liquid.emitted_mass,
                          liquid.killed_mass],
                  outputs=[self.sums], device=self.device)

    def finish(self, a) -> tuple[float, float, float, float, float]:
        """`read`'s totals from `sums` copied to the host (numpy float64)."""
        parts = a[:4 * LEDGER_CHUNKS].reshape(LEDGER_CHUNKS, 4).sum(axis=0)
        return (float(a[4 * LEDGER_CHUNKS]), float(parts[0]), float(parts[1]), float(parts[2] + parts[3]),
                float(a[4 * LEDGER_CHUNKS + 1]))


def compute_ledger(injected: float, free: float, in_flight: float, absorbed: float, killed: float) -> dict:
    """Ledger dict [kg] with the relative error [-] (error relative to max(injected, 1e-30))."""
    total = free + in_flight + absorbed + killed
    err = abs(injected - total) / max(abs(injected), 1.0e-30) if (injected != 0.0 or total != 0.0) else 0.0
    return {
        "injected": float(injected),
        "free": float(free),
        "in_flight": float(in_flight),
        "absorbed": float(absorbed),
        "killed": float(killed),
        "error": float(err),
    }


def check(ledger: dict, tolerance: float = LEDGER_TOLERANCE, frame: int | None = None):
    """Raise RuntimeError('mass ledger drifted ...') when the relative error exceeds tolerance."""
    if not np.isfinite(ledger["error"]) or ledger["error"] > tolerance:
        where = f" at frame {frame}" if frame is not None else ""
        raise RuntimeError(
            "mass ledger drifted{}: injected={:.9e} kg, free={:.9e} kg, in_flight={:.9e} kg, "
            "absorbed={:.9e} kg, killed={:.9e} kg, relative error={:.3e} > {:.1e}".format(
                where, ledger["injected"], ledger["free"], ledger["in_flight"], ledger["absorbed"],
                ledger["killed"], ledger["error"], tolerance,
            )
        )
