"""Liquid sources: deterministic, host-scheduled emission into the solver's free capacity.

* `BoxSource` / `SphereSource`: the lattice points of spacing 2 r0 inside the box / ball
  appear once, in the first step whose interval [t, t + dt) reaches `start_time`; each
  particle has the nominal mass m0 = rho0 (2 r0)^3 and radius r0.
* `NozzleSource`: a disc of radius R perpendicular to `direction`, filled with a square
  lattice of spacing 2 r0 scaled to equal shares of the disc's area (`square_disc`: with the
  layers 2 r0 apart, the box sources' cubic lattice, at the SPH rest density inside). Layers
  leave the nozzle at t_k = start_time + k tau; over a finite
  window [start_time, stop_time) there are N = max(1, round(duration speed / (2 r0))) layers
  and tau = duration / N, so consecutive layers are ~2 r0 apart along the stream. Each layer
  carries exactly rho0 pi R^2 speed tau, so the delivered mass over the window is
  rho0 pi R^2 speed (stop - start) (float rounding only). The per-particle mass is that
  layer mass / n_disc, and the radius follows the mass convention r = r0 (m / m0)^(1/3).
  A layer emitted during [t, t + dt) is placed at origin + direction speed (t - t_k)
  (behind the nozzle plane), so after the step's advection it sits where a continuous
  stream would be. The nozzle's barrel (`NozzleSource.barrel_length`, 4 r0 by default) is the
  liquid behind a real nozzle: every particle inside it leaves each step at the nozzle velocity
  (`hold_in_barrels`, after the constant-density solve; SPlisHSPlasH's emitters animate their
  particles the same way). Without it the stream's pressure pushes the newest layers back onto
  the next ones at every emission, the layers near the nozzle slow down and pile up, and the
  jet bursts into spray (zero gravity, 3 m/s: particles at 5-7 m/s within 0.1 s; with the
  barrel and the square lattice every particle keeps 3.000 m/s).

All particles of one emission are written with one kernel launch starting at the device
count; a tiny single-thread kernel then advances `count`, `next_id` and the device mass
accumulator. Nothing is read back: the capacity check runs on the device (particles beyond
the capacity are not written, the request is recorded in `SourceSet.overflow`) and
`check_overflow()` raises once per frame (from `LiquidSolver.end_frame`), so emitting
substeps need no host synchronisation.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp
from ..build_options import module_options

from ..spec import BoxSource, NozzleSource, SphereSource

wp.set_module_options(module_options("sph"))  # forward-only kernels; fast math per WICK_FAST_MATH

__all__ = ["SourceSet", "emit_particles", "advance_count", "box_lattice", "sphere_lattice",
           "square_disc"]

_INFINITE_STOP = 1.0e8
"""stop_time beyond which a nozzle is treated as never stopping [s]."""


@wp.kernel
def emit_particles(
    base: wp.array(dtype=wp.vec3),
    n_per_layer: int,
    shift0: wp.vec3,
    layer_step: wp.vec3,
    velocity: wp.vec3,
    mass_value: float,
    radius_value: float,
    count: wp.array(dtype=wp.int32),
    next_id: wp.array(dtype=wp.int32),
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    mass: wp.array(dtype=wp.float32),
    radius: wp.array(dtype=wp.float32),
    ids: wp.array(dtype=wp.int32),
    density: wp.array(dtype=wp.float32),
    remove_flag: wp.array(dtype=wp.int32),
    drip_age: wp.array(dtype=wp.float32),
    kappa: wp.array(dtype=wp.float32),
    kappa_v: wp.array(dtype=wp.float32),
    rest_density: float,
    capacity: int,
):
    """Particle k -> slot count[0] + k: x = base[k % n] + shift0 + (k / n) layer_step
    (nothing written beyond `capacity`: advance_count records the overflow)."""
    k = wp.tid()
    i = count[0] + k
    if i >= capacity:
        return
    layer = k / n_per_layer
    x[i] = base[k % n_per_layer] + shift0 + float(layer) * layer_step
    v[i] = velocity
    mass[i] = mass_value
    radius[i] = radius_value
    ids[i] = next_id[0] + k
    density[i] = rest_density
    remove_flag[i] = 0
    drip_age[i] = -1.0
    kappa[i] = 0.0
    kappa_v[i] = 0.0


@wp.kernel
def hold_in_barrels(count: wp.array(dtype=wp.int32), dt: float, x: wp.array(dtype=wp.vec3),
                    origin: wp.array(dtype=wp.vec3), axis: wp.array(dtype=wp.vec3),
                    barrel: wp.array(dtype=wp.vec4), n_barrels: int, v: wp.array(dtype=wp.vec3)):
    """The nozzles' barrels (SPlisHSPlasH's particles "animated by the emitter"): a particle
    within barrel k -- axial distance s = (x - origin) . axis in [-speed dt, length],
    radial distance <= radius + r0 (barrel[k][0]) -- leaves the step with the nozzle velocity speed * axis,
    whatever the solves gave it. barrel[k] = (radius + r0, length, speed, active); the barrels
    push the stream like the liquid behind a real nozzle, so that the pressure of the stream
    cannot push the newest layers back into the next ones (velocity [m/s], vec3[C])."""
    i = wp.tid()
    if i >= count[0]:
        return
    xi = x[i]
    for k in range(n_barrels):
        b = barrel[k]
        if b[3] > 0.0:
            a = axis[k]
            d = xi - origin[k]
            sa = wp.dot(d, a)
            r = d - sa * a
            # (a layer due in this step was placed up to speed dt behind the nozzle plane)
            if sa <= b[1] and sa >= -(b[2] * dt) - 1.0e-3 * b[1] and wp.dot(r, r) <= b[0] * b[0]:
                v[i] = b[2] * a
                return


@wp.kernel
def set_barrel_active(barrel: wp.array(dtype=wp.vec4), k: int, active: float):
    """barrel[k][3] = active (1: the barrel holds its particles, 0: off) [-]."""
    b = barrel[k]
    barrel[k] = wp.vec4(b[0], b[1], b[2], active)


@wp.kernel
def advance_count(count: wp.array(dtype=wp.int32), next_id: wp.array(dtype=wp.int32), n: int,
                  emitted: wp.array(dtype=wp.float64), particle_mass: wp.float64, capacity: int,
                  overflow: wp.array(dtype=wp.int32)):
    """count += the particles actually stored (at most up to `capacity`); emitted mass +=
    their mass (float64); a request beyond the capacity is recorded in overflow = [requested
    active total, active before] (the first one only) for the frame-end check."""
    c = count[0]
    stored = wp.min(n, capacity - c)
    if stored < n and overflow[0] == 0:
        overflow[0] = c + n
        overflow[1] = c
    if stored <= 0:
        return
    count[0] = c + stored
    next_id[0] = next_id[0] + stored
    emitted[0] = emitted[0] + wp.float64(stored) * particle_mass


# --------------------------------------------------------------------------------------
def box_lattice(lower, upper, spacing: float) -> np.ndarray:
    """Cubic lattice points of `spacing` inside [lower, upper], centred in the box, [N, 3]."""
    lo = np.asarray(lower, np.float64)
    hi = np.asarray(upper, np.float64)
    ext = hi - lo
    if np.any(ext <= 0.0):
        raise ValueError(f"box source: upper {tuple(upper)} must exceed lower {tuple(lower)}")
    n = np.maximum(1, np.floor(ext / spacing + 1e-6)).astype(int)
    start = lo + 0.5 * (ext - (n - 1) * spacing)
    axes = [start[k] + spacing * np.arange(n[k]) for k in range(3)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return g.astype(np.float32)


def sphere_lattice(center, radius: float, spacing: float) -> np.ndarray:
    """Cubic lattice points (one at the centre) with |p - c| <= radius, [N, 3]."""
    if radius <= 0.0:
        raise ValueError(f"sphere source: radius must be > 0, got {radius}")
    c = np.asarray(center, np.float64)
    m = int(math.floor(radius / spacing + 1e-6))
    k = np.arange(-m, m + 1) * spacing
    g = np.stack(np.meshgrid(k, k, k, indexing="ij"), -1).reshape(-1, 3)
    g = g[np.linalg.norm(g, axis=1) <= radius + 1e-6 * spacing]
    return (g + c).astype(np.float32)


def square_disc(radius: float, spacing: float, direction) -> np.ndarray:
    """The points of a square lattice of `spacing` (cell centres at (i + 1/2, j + 1/2) spacing)
    inside the disc |p| <= radius perpendicular to direction, relative to the disc centre,
    [N, 3] (at least the centre point), scaled by sqrt(pi radius^2 / (N spacing^2)) so that
    each point stands for the same share of the disc's area: a layer of them at the layers'
    spacing 2 r0 is then the box sources' cubic lattice, at the SPH rest density in its
    interior (a hexagonal disc stacked at 2 r0 is 3 % denser there, and its stream speeds up by
    6 % as it expands; fourteenth session)."""
    d = np.asarray(direction, np.float64)
    d = d / np.linalg.norm(d)
    helper = np.array([1.0, 0.0, 0.0]) if abs(d[0]) < 0.9 else np.array([0.0, 0.0, 1.0])
    t1 = np.cross(d, helper)
    t1 /= np.linalg.norm(t1)
    t2 = np.cross(d, t1)
    m = int(math.ceil(radius / spacing)) + 1
    ij = np.arange(-m, m) + 0.5
    u, w = np.meshgrid(ij * spacing, ij * spacing, indexing="ij")
    inside = u * u + w * w <= radius * radius + 1e-9 * spacing * spacing
    p = np.stack([u[inside], w[inside]], axis=1)
    if p.shape[0] == 0:
        return np.zeros((1, 3), np.float32)
    p *= math.sqrt(math.pi * radius * radius / (p.shape[0] * spacing * spacing))
    return (p[:, 0:1] * t1 + p[:, 1:2] * t2).astype(np.float32)


# --------------------------------------------------------------------------------------
class _Emitter:
    def __init__(self, spec, r0: float, rho0: float, device):
        self.spec = spec
        s = 2.0 * r0
        m0 = rho0 * s ** 3
        self.done = False
        """Box/sphere: emitted already [bool]."""
        self.layers_emitted = 0
        """Nozzle: layers emitted so far [count]."""
        if isinstance(spec, BoxSource):
            pts = box_lattice(spec.lower, spec.upper, s)
            self.kind = "block"
            self.mass = m0
            self.radius = r0
        elif isinstance(spec, SphereSource):
            pts = sphere_lattice(spec.center, spec.radius, s)
            self.kind = "block"
            self.mass = m0
            self.radius = r0
        elif isinstance(spec, NozzleSource):
            if spec.speed <= 0.0 or spec.radius <= 0.0:
                raise ValueError(f"nozzle {spec.name!r}: speed and radius must be > 0")
            d = np.asarray(spec.direction, np.float64)
            if np.linalg.norm(d) < 1e-12:
                raise ValueError(f"nozzle {spec.name!r}: direction must be non-zero")
            self.direction = d / np.linalg.norm(d)
            pts = square_disc(spec.radius, s, self.direction)
            duration = float(spec.stop_time) - float(spec.start_time)
            if duration <= 0.0:
                self.n_layers = 0
                self.tau = s / spec.speed
            elif spec.stop_time >= _INFINITE_STOP:
                self.n_layers = None  # unbounded
                self.tau = s / spec.speed
            else:
                self.n_layers = max(1, int(round(duration * spec.speed / s)))
                self.tau = duration / self.n_layers
            self.layer_mass = rho0 * math.pi * spec.radius ** 2 * spec.speed * self.tau
            """Mass of one layer [kg] (exact share of the configured flow)."""
            self.kind = "nozzle"
            self.barrel_length = 4.0 * r0 if spec.barrel_length is None else float(spec.barrel_length)
            """Barrel length [m] (NozzleSource.barrel_length; 4 r0 by default, 0: none)."""
            if self.barrel_length < 0.0:
                raise ValueError(f"nozzle {spec.name!r}: barrel_length must be >= 0")
            self.mass = self.layer_mass / pts.shape[0]
            self.radius = r0 * (self.mass / m0) ** (1.0 / 3.0)
        else:
            raise TypeError(f"unknown source type {type(spec).__name__}")
        self.n_per_layer = int(pts.shape[0])
        self.base = wp.array(pts, dtype=wp.vec3, device=device)
        """Lattice / disc points [m], vec3[n_per_layer] (nozzle: relative to origin)."""

    def due(self, t: float, dt: float):
        """(n_layers, shift0, layer_step) to emit in [t, t + dt); n_layers = 0 if none."""
        sp = self.spec
        if self.kind == "block":
            if not self.done and sp.start_time <= t + dt:
                return 1, np.zeros(3), np.zeros(3)
            return 0, None, None
        # nozzle: layers k with t_k = start + k tau < t + dt (and k < N)
        k0 = self.layers_emitted
        k_end = int(math.floor((t + dt - sp.start_time) / self.tau - 1e-9)) + 1
        k_end = max(k_end, 0)
        if self.n_layers is not None:
            k_end = min(k_end, self.n_layers)
        n = k_end - k0
        if n <= 0:
            return 0, None, None
        t_k0 = sp.start_time + k0 * self.tau
        dirv = self.direction
        shift0 = np.asarray(sp.origin, np.float64) + dirv * sp.speed * (t - t_k0)
        step = -dirv * sp.speed * self.tau
        return n, shift0, step

    def mark(self, n_layers: int):
        if self.kind == "block":
            self.done = True
        else:
            self.layers_emitted += n_layers

    def velocity(self):
        if self.kind == "nozzle":
            return self.direction * self.spec.speed
        return np.asarray(self.spec.velocity, np.float64)


class SourceSet:
    """All sources of a scene with their host-side emission schedule."""

    def __init__(self, sources: list, r0: float, rho0: float, device):
        self.device = wp.get_device(device)
        self.rho0 = float(rho0)
        self.emitters = [_Emitter(s, r0, rho0, self.device) for s in sources]
        self.barrels = [e for e in self.emitters if e.kind == "nozzle" and e.barrel_length > 0.0]
        """The nozzle emitters with a barrel (NozzleSource.barrel_length > 0)."""
        self.barrel_origin = wp.array([tuple(e.spec.origin) for e in self.barrels] or [(0.0, 0.0, 0.0)],
                                      dtype=wp.vec3, device=self.device)
        """Nozzle centres of the barrels [m], vec3[max(barrels, 1)]."""
        self.barrel_axis = wp.array([tuple(e.direction) for e in self.barrels] or [(0.0, 0.0, 1.0)],
                                    dtype=wp.vec3, device=self.device)
        """Stream directions of the barrels [-], vec3[max(barrels, 1)]."""
        self.barrel = wp.array([(e.spec.radius + r0, e.barrel_length, e.spec.speed, 0.0) for e in self.barrels]
                               or [(0.0, 0.0, 0.0, 0.0)], dtype=wp.vec4, device=self.device)
        """(radius + r0 [m], length [m], speed [m/s], active [0/1]) of each barrel, vec4[max(barrels, 1)]."""
        self._barrel_on = [False] * len(self.barrels)
        """Host copy of the barrels' active flags (set in `emit`, read by `hold_in_barrels`)."""
        self.overflow = wp.zeros(2, dtype=wp.int32, device=self.device)
        """[requested active count, active count before] of the first emission that did not
        fit the liquid capacity (0 = none), int32[2] (device; read by check_overflow)."""

    def check_overflow(self, capacity: int, t: float, host=None):
        """Raise RuntimeError when an emission since the start did not fit `capacity`
        (one host read of two ints; called once per frame). host: `overflow` already copied
        to the host (numpy int32[2], a batched read of the frame's checks), else read here."""
        if not self.emitters:
            return
        req, active = (int(a) for a in (self.overflow.numpy() if host is None else host))
        if req == 0:
            return
        names = ", ".join(e.spec.name for e in self.emitters)
        raise RuntimeError(
            f"liquid capacity exhausted: capacity is {capacity} particles, {active} were active and "
            f"the sources [{names}] requested {req - active} more (before t={t:.6g} s); raise "
            f"liquid.capacity to at least {req}")

    def emit(self, solver, t: float, dt: float) -> float:
        """Append the particles due in [t, t + dt) to `solver` (a LiquidSolver). Returns the
        mass added [kg]."""
        self._update_barrels(t, dt)
        plan = []
        total = 0
        for e in self.emitters:
            n, shift0, step = e.due(t, dt)
            if n > 0:
                plan.append((e, n, shift0, step))
                total += n * e.n_per_layer
        if not plan:
            return 0.0
        cap = solver.capacity
        added = 0.0
        for e, n, shift0, step in plan:
            n_part = n * e.n_per_layer
            m = float(np.float32(e.mass))
            wp.launch(emit_particles, dim=n_part,
                      inputs=[e.base, e.n_per_layer, wp.vec3(*shift0), wp.vec3(*step),
                              wp.vec3(*e.velocity()), m, float(e.radius),
                              solver.count, solver.next_id,
                              solver.x, solver.v, solver.mass, solver.radius, solver.ids,
                              solver.density, solver.remove_flag, solver.drip_age,
                              solver.kappa, solver.kappa_v, self.rho0, cap],
                      device=self.device)
            mass_added = n_part * m  # float64 sum of the float32 masses (all stored unless overflow)
            wp.launch(advance_count, dim=1,
                      inputs=[solver.count, solver.next_id, n_part, solver.emitted_mass,
                              wp.float64(m), cap, self.overflow], device=self.device)
            e.mark(n)
            added += mass_added
        return added

    def _update_barrels(self, t: float, dt: float):
        """A barrel holds its particles from the first step that emits until the last layer has
        left it (stop_time + length / speed); the flag is written only when it changes (one tiny
        launch, no host read), so a substep's CUDA graph reads it in place."""
        for k, e in enumerate(self.barrels):
            sp = e.spec
            on = (t + dt > sp.start_time) and (t < sp.stop_time + e.barrel_length / sp.speed)
            if on != self._barrel_on[k]:
                wp.launch(set_barrel_active, dim=1, inputs=[self.barrel, k, 1.0 if on else 0.0], device=self.device)
                self._barrel_on[k] = on

    def hold(self, solver, dt: float):
        """Step 7b (after the constant-density solve, before advection): the particles inside
        the nozzles' barrels take the nozzle velocity (`hold_in_barrels`). The same launch every
        step (the flags live on the device): part of the substep's CUDA graph."""
        if not self.barrels:
            return
        wp.launch(hold_in_barrels, dim=solver.capacity,
                  inputs=[solver.count, float(dt), solver.x, self.barrel_origin, self.barrel_axis, self.barrel,
                          len(self.barrels)], outputs=[solver.v], device=self.device)

    # ----------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "source_done": np.array([e.done for e in self.emitters], np.int32),
            "source_layers": np.array([e.layers_emitted for e in self.emitters], np.int64),
        }

    def load_state_dict(self, d: dict):
        done = d.get("source_done")
        layers = d.get("source_layers")
        for i, e in enumerate(self.emitters):
            if done is not None and i < len(done):
                e.done = bool(done[i])
            if layers is not None and i < len(layers):
                e.layers_emitted = int(layers[i])
