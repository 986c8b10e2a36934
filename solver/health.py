"""Blow-up detection: once per frame, on the device, is the simulation still sane?

`HealthMonitor.check()` runs one reduction kernel per check after a frame's substeps and
reads the results with a single small host copy (no host sync inside substeps):

* liquid (`check_liquid`): non-finite positions or velocities of the active particles
  (count-aware, `liquid.count`), and the largest speed [m/s];
* cloth (`check_cloth_nodes`): non-finite node positions or velocities, largest speed;
* cloth stretch (`check_cloth_stretch`): the largest edge length over rest length divided by
  the material's `stretch_limit` [-] (strain limiting keeps it near 1);
* coupling (`check_coupling`): non-finite node liquid masses (float64) or saturations of the
  porous model;
* the DFSPH average density error of the last constant-density solve, from
  `liquid.stats()["density_error"]` (fraction of rho0), when the liquid provides it.

Any failure raises :class:`SimulationBlowUp` naming the stage (``liquid``, ``cloth`` or
``coupling``), what went wrong and the frame index; the runner adds the shot frame and the
last good checkpoint. The reductions use integer `atomic_add` and float `atomic_max`, which
are order independent, so the check itself is deterministic on every device.

Imports only warp and numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import warp as wp

wp.set_module_options({"enable_backward": False})  # forward-only kernels (compile time)

__all__ = ["HealthLimits", "HealthMonitor", "SimulationBlowUp", "STAGES"]

STAGES = ("liquid", "cloth", "coupling")
"""Stages a blow-up is attributed to, in substep order (liquid step, cloth step, porous model)."""


class SimulationBlowUp(RuntimeError):
    """The simulation became non-finite or left its bounds; it stopped at `frame`.

    Attributes: `stage` (liquid | cloth | coupling), `reason`, `frame_index` (frames completed
    since the shot start when it was detected), `frame` (shot frame number, set by the runner),
    `checkpoint` (last good checkpoint path or None, set by the runner), `failures`
    (every (stage, reason) found)."""

    def __init__(self, stage: str, reason: str, frame_index: int, failures=None,
                 frame: int | None = None, checkpoint=None):
        self.stage, self.reason, self.frame_index = stage, reason, int(frame_index)
        self.failures = list(failures or [(stage, reason)])
        self.frame = frame
        self.checkpoint = checkpoint
        super().__init__(self._text())

    def _text(self) -> str:
        where = f"frame {self.frame}" if self.frame is not None else f"frame index {self.frame_index}"
        others = [f"{s}: {r}" for s, r in self.failures[1:]]
        text = f"simulation blew up at {where} in stage '{self.stage}': {self.reason}"
        if others:
            text += " (also " + "; ".join(others) + ")"
        if self.frame is not None:
            text += (f"; last good checkpoint: {self.checkpoint}" if self.checkpoint
                     else "; last good checkpoint: none (no checkpoint before this frame)")
        return text

    def locate(self, frame: int, checkpoint=None) -> "SimulationBlowUp":
        """Set the shot frame and the last good checkpoint (the message follows)."""
        self.frame, self.checkpoint = int(frame), checkpoint
        self.args = (self._text(),)
        return self

    def __str__(self):
        return self._text()


@dataclass
class HealthLimits:
    """Bounds of a sane simulation (checked once per frame)."""

    enabled: bool = True
    max_density_error: float = 0.1
    """Largest DFSPH average density error after the constant-density solve [fraction of rho0]."""
    max_stretch: float = 3.0
    """Largest edge length / (rest length x material stretch_limit) of any cloth edge [-]."""
    max_speed: float = 1.0e4
    """Largest liquid or cloth speed [m/s]."""


# ---- kernels ---------------------------------------------------------------------------
@wp.func
def _finite3(p: wp.vec3):
    return wp.isfinite(p[0]) and wp.isfinite(p[1]) and wp.isfinite(p[2])


@wp.kernel
def check_liquid(count: wp.array(dtype=wp.int32), x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3),
                 flags: wp.array(dtype=wp.int32), fmax: wp.array(dtype=wp.float32)):
    """flags[0] += non-finite x, flags[1] += non-finite v, fmax[0] = max |v| (active only)."""
    i = wp.tid()
    if i >= count[0]:
        return
    if not _finite3(x[i]):
        wp.atomic_add(flags, 0, 1)
    vi = v[i]
    if not _finite3(vi):
        wp.atomic_add(flags, 1, 1)
    else:
        wp.atomic_max(fmax, 0, wp.length(vi))


@wp.kernel
def check_cloth_nodes(x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3),
                      flags: wp.array(dtype=wp.int32), fmax: wp.array(dtype=wp.float32)):
    """flags[2] += non-finite x, flags[3] += non-finite v, fmax[1] = max |v|."""
    i = wp.tid()
    if not _finite3(x[i]):
        wp.atomic_add(flags, 2, 1)
    vi = v[i]
    if not _finite3(vi):
        wp.atomic_add(flags, 3, 1)
    else:
        wp.atomic_max(fmax, 1, wp.length(vi))


@wp.kernel
def check_cloth_stretch(x: wp.array(dtype=wp.vec3), edges: wp.array(dtype=wp.vec2i),
                        rest: wp.array(dtype=wp.float32), limit: wp.array(dtype=wp.float32),
                        fmax: wp.array(dtype=wp.float32)):
    """fmax[2] = max_e |x_a - x_b| / (rest_e limit_e) over finite edges."""
    e = wp.tid()
    ab = edges[e]
    d = wp.length(x[ab[1]] - x[ab[0]])
    r = rest[e] * wp.max(limit[e], 1.0)
    if wp.isfinite(d) and r > 0.0:
        wp.atomic_max(fmax, 2, d / r)


@wp.kernel
def check_coupling(node_mass: wp.array(dtype=wp.float64), node_sat: wp.array(dtype=wp.float32),
                   flags: wp.array(dtype=wp.int32)):
    """flags[4] += non-finite node liquid masses or saturations."""
    i = wp.tid()
    if not (wp.isfinite(node_mass[i]) and wp.isfinite(node_sat[i])):
        wp.atomic_add(flags, 4, 1)


# ---- monitor ---------------------------------------------------------------------------
class HealthMonitor:
    """Per-frame blow-up checks of a Simulation's liquid, cloth and coupler."""

    def __init__(self, liquid, cloth, coupler, device, limits: HealthLimits | None = None):
        self.liquid, self.cloth, self.coupler = liquid, cloth, coupler
        self.device = wp.get_device(device)
        self.limits = limits or HealthLimits()
        self.flags = wp.zeros(8, dtype=wp.int32, device=self.device)
        """Non-finite counts: liquid x, liquid v, cloth x, cloth v, coupling [count], int32[8]."""
        self.fmax = wp.zeros(4, dtype=wp.float32, device=self.device)
        """Largest liquid speed [m/s], cloth speed [m/s], relative stretch [-], float32[4]."""
        self.last = {}
        """Values of the last check (host floats / ints)."""

    def _launch(self):
        d = self.device
        self.flags.zero_()
        self.fmax.zero_()
        L = self.liquid
        if L is not None and getattr(L, "capacity", 0) > 0:
            wp.launch(check_liquid, dim=L.capacity, inputs=[L.count, L.x, L.v, self.flags, self.fmax], device=d)
        C = self.cloth
        n = int(C.x.shape[0]) if C is not None and getattr(C, "x", None) is not None else 0
        if n > 0:
            wp.launch(check_cloth_nodes, dim=n, inputs=[C.x, C.v, self.flags, self.fmax], device=d)
            E = int(C.edge_indices.shape[0]) if getattr(C, "edge_indices", None) is not None else 0
            if E > 0:
                wp.launch(check_cloth_stretch, dim=E,
                          inputs=[C.x, C.edge_indices, C.edge_rest, C.edge_stretch, self.fmax], device=d)
        K = self.coupler
        if K is not None and getattr(K, "has_cloth", False) and getattr(K, "node_mass", None) is not None:
            wp.launch(check_coupling, dim=int(K.node_mass.shape[0]), inputs=[K.node_mass, K.node_sat, self.flags],
                      device=d)

    def launch(self):
        """Queue the check kernels (for a batched read: `reads`, then `measure(host)`)."""
        self._launch()

    def _barrier_fail(self):
        """The cloth's sticky grid-barrier failure word (solver/grid_barrier.py), or None."""
        b = getattr(self.cloth, "grid_barrier", None) if self.cloth is not None else None
        return None if b is None else b.fail

    def reads(self) -> dict:
        """The words `measure` reads, as (array, count) by name (Simulation.end_frame_checks)."""
        out = {"health.flags": (self.flags, self.flags.shape[0]), "health.fmax": (self.fmax, self.fmax.shape[0])}
        bf = self._barrier_fail()
        if bf is not None:
            out["health.barrier_fail"] = (bf, 1)
        return out

    def measure(self, host=None) -> dict:
        """Run the checks; return the host values (one copy of flags and maxima). host: after
        `launch`, the words of `reads` and of the liquid's `frame_check_reads` already copied
        to the host in one batch."""
        bf = self._barrier_fail()
        if host is None:
            self._launch()
            fl = self.flags.numpy()
            fm = self.fmax.numpy()
            bfail = int(bf.numpy()[0]) if bf is not None else 0
        else:
            fl = host["health.flags"]
            fm = host["health.fmax"]
            bfail = int(host["health.barrier_fail"][0]) if bf is not None else 0
        out = {"liquid_nonfinite_x": int(fl[0]), "liquid_nonfinite_v": int(fl[1]),
               "cloth_nonfinite_x": int(fl[2]), "cloth_nonfinite_v": int(fl[3]),
               "coupling_nonfinite": int(fl[4]), "liquid_max_speed": float(fm[0]),
               "cloth_max_speed": float(fm[1]), "cloth_max_stretch": float(fm[2]),
               "density_error": None, "cloth_barrier_timeout": bfail}
        stats = getattr(self.liquid, "stats", None)
        if callable(stats):
            s = stats(host)
            if s.get("steps", 1) and s.get("count", 1) and "density_error" in s:
                out["density_error"] = float(s["density_error"])
        self.last = out
        return out

    def failures(self, m: dict) -> list[tuple[str, str]]:
        """(stage, reason) of every bound a measurement breaks, in substep order."""
        lim = self.limits
        out = []
        if m["liquid_nonfinite_x"] or m["liquid_nonfinite_v"]:
            out.append(("liquid", f"{m['liquid_nonfinite_x']} non-finite position(s) and "
                                  f"{m['liquid_nonfinite_v']} non-finite velocity(ies) of liquid particles"))
        elif m["liquid_max_speed"] > lim.max_speed:
            out.append(("liquid", f"liquid speed {m['liquid_max_speed']:.4g} m/s exceeds {lim.max_speed:g} m/s"))
        de = m.get("density_error")
        if de is not None and not (de <= lim.max_density_error):
            out.append(("liquid", f"DFSPH average density error {de:.4g} exceeds {lim.max_density_error:g} "
                                  "(fraction of rest density)"))
        if m.get("cloth_barrier_timeout"):
            out.append(("cloth", "a grid barrier of the cloth's persistent PD / strain-limiting launch timed out (not "
                                 "every block of the launch was resident: a GPU shared with other work?), so the "
                                 "cloth's step is not valid; set cloth_solver.persistent_loops: false"))
        if m["cloth_nonfinite_x"] or m["cloth_nonfinite_v"]:
            out.append(("cloth", f"{m['cloth_nonfinite_x']} non-finite position(s) and "
                                 f"{m['cloth_nonfinite_v']} non-finite velocity(ies) of cloth nodes"))
        else:
            if m["cloth_max_speed"] > lim.max_speed:
                out.append(("cloth", f"cloth speed {m['cloth_max_speed']:.4g} m/s exceeds {lim.max_speed:g} m/s"))
            if m["cloth_max_stretch"] > lim.max_stretch:
                out.append(("cloth", f"cloth edge stretched {m['cloth_max_stretch']:.4g} x its stretch limit "
                                     f"(bound {lim.max_stretch:g})"))
        if m["coupling_nonfinite"]:
            out.append(("coupling", f"{m['coupling_nonfinite']} cloth node(s) with non-finite liquid mass or "
                                    "saturation"))
        return out

    def check(self, frame_index: int, host=None) -> dict:
        """Measure; raise SimulationBlowUp if any bound is broken. Returns the measurement.
        host: as for `measure` (the kernels launched before the batched copy)."""
        if not self.limits.enabled:
            return {}
        m = self.measure(host)
        bad = self.failures(m)
        if bad:
            stage, reason = bad[0]
            raise SimulationBlowUp(stage, reason, frame_index, failures=bad)
        return m
