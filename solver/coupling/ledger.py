"""Mass ledger of the wet-cloth simulation (issue 4, item 9).

Every frame the coupler checks, in float64 on the host,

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

LEDGER_TOLERANCE = 1.0e-5
"""Allowed relative mass-ledger error [-] (issue 4, item 9)."""

LEDGER_KEYS = ("injected", "free", "in_flight", "absorbed", "killed", "error")


def _host_scalar(arr) -> float:
    """First element of a warp/numpy array or a Python number, as float64 (0 if None)."""
    if arr is None:
        return 0.0
    if isinstance(arr, wp.array):
        a = arr.numpy()
        return float(np.asarray(a, dtype=np.float64).reshape(-1).sum()) if a.size else 0.0
    a = np.asarray(arr, dtype=np.float64).reshape(-1)
    return float(a.sum()) if a.size else 0.0


def liquid_mass_split(liquid) -> tuple[float, float]:
    """Host float64 sums (free, in_flight) [kg] of the active liquid particles.

    Particles flagged in ``remove_flag`` are still counted (their mass is either zeroed by
    the coupler when absorbed, or counted as killed by the liquid at compaction).
    """
    count = int(liquid.count.numpy()[0])
    if count <= 0:
        return 0.0, 0.0
    mass = liquid.mass.numpy()[:count].astype(np.float64)
    age = getattr(liquid, "drip_age", None)
    if age is None:
        return float(mass.sum()), 0.0
    drip = age.numpy()[:count] >= 0.0
    return float(mass[~drip].sum()), float(mass[drip].sum())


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
