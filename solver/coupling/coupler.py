"""The coupler: every exchange between liquid and cloth (issue 4; seed paper by Moon & Kim).

Placeholder with the full contract; with no cloth in the scene every method is a cheap no-op
and the ledger is liquid-only (injected vs free vs killed).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from . import ledger as _ledger


class Coupler:
    """Pore particles, porous model (seed eqs 1-9), liquid-cloth CCD and the mass ledger."""

    def __init__(self, scene, liquid, cloth, device=None):
        self.scene = scene
        self.liquid = liquid
        self.cloth = cloth
        self.device = wp.get_device(device)
        self.has_cloth = bool(scene.cloths)
        self.frame_count = 0
        self.injected_initial = 0.0
        """Liquid pre-loaded into the cloths at build time [kg] (float64 on the host)."""
        self._last_ledger = None

    # ------------------------------------------------------------------ substep hooks
    def update_pore_particles(self):
        if not self.has_cloth:
            return

    def liquid_cloth_ccd(self, dt: float):
        if not self.has_cloth:
            return

    def liquid_to_cloth_forces(self):
        if not self.has_cloth:
            return

    def porous_step(self, dt: float):
        if not self.has_cloth:
            return

    # ------------------------------------------------------------------ ledger
    def ledger(self) -> dict:
        injected = _ledger._host_scalar(getattr(self.liquid, "emitted_mass", None)) + self.injected_initial
        free, in_flight = _ledger.liquid_mass_split(self.liquid)
        killed = _ledger._host_scalar(getattr(self.liquid, "killed_mass", None))
        absorbed = 0.0
        out = _ledger.compute_ledger(injected, free, in_flight, absorbed, killed)
        self._last_ledger = out
        return out

    def check_ledger(self):
        self.frame_count += 1
        led = self.ledger()
        _ledger.check(led, frame=self.frame_count)
        return led

    def frame_state(self) -> dict:
        led = self._last_ledger if self._last_ledger is not None else self.ledger()
        return {"ledger_" + k: np.float64(v) for k, v in led.items()}

    def state_dict(self) -> dict:
        return {"injected_initial": np.float64(self.injected_initial), "frame_count": np.int64(self.frame_count)}

    def load_state_dict(self, d: dict):
        if "injected_initial" in d:
            self.injected_initial = float(d["injected_initial"])
        if "frame_count" in d:
            self.frame_count = int(d["frame_count"])
