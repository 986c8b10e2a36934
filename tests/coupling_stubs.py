"""Tiny stand-ins for LiquidSolver / ClothSolver used by the coupler unit tests.

They carry exactly the documented attributes the coupler reads (docs/architecture.md), as
plain warp arrays, so the porous kernels can be tested on hand-made configurations.
"""

from __future__ import annotations

import os
from types import SimpleNamespace

import numpy as np
import warp as wp

from wick.solver.spec import ClothMaterial, ClothSpec, PorousParams, SceneSpec

DEVICE = os.environ.get("WICK_TEST_DEVICE", "cpu")


def grid_cloth(nx: int, ny: int, spacing: float, plane: str = "xz", origin=(0.0, 0.0, 0.0)):
    """A (nx+1) x (ny+1) node sheet: vertices float32[V, 3], triangles int32[T, 3]."""
    verts = []
    for j in range(ny + 1):
        for i in range(nx + 1):
            a, b = i * spacing, j * spacing
            if plane == "xz":
                verts.append((origin[0] + a, origin[1], origin[2] + b))
            else:  # "xy": hanging (vertical) sheet
                verts.append((origin[0] + a, origin[1] + b, origin[2]))
    tris = []
    for j in range(ny):
        for i in range(nx):
            v0 = j * (nx + 1) + i
            v1, v2, v3 = v0 + 1, v0 + nx + 1, v0 + nx + 2
            tris.append((v0, v1, v3))
            tris.append((v0, v3, v2))
    return np.asarray(verts, np.float32), np.asarray(tris, np.int32)


def make_scene(verts, tris, r0=0.005, porous=None, initial_saturation=0.0, porosity=0.5, gravity=(0.0, -9.81, 0.0),
               capacity=64, substeps=8, frame_dt=1.0 / 24.0, pins=None):
    scene = SceneSpec(gravity=gravity, substeps=substeps, frame_dt=frame_dt)
    scene.liquid.particle_radius = r0
    scene.liquid.capacity = capacity
    scene.porous = porous or PorousParams()
    if scene.porous.concurrent_diffusion is None:
        # these scenes drive porous_step by hand, as the serial substep does (the concurrent
        # diffusion, on by default, leaves each step's diffusion to the next substep's start or
        # the frame's end: Simulation forks and flushes it)
        scene.porous.concurrent_diffusion = False
    scene.cloths = [ClothSpec(name="sheet", vertices=verts, triangles=tris,
                              material=ClothMaterial(porosity=porosity), initial_saturation=initial_saturation,
                              pin_indices=np.asarray(pins if pins is not None else [], np.int32))]
    return scene


class StubCloth:
    def __init__(self, scene, device=DEVICE):
        c = scene.cloths[0]
        v = np.asarray(c.vertices, np.float32)
        t = np.asarray(c.triangles, np.int32)
        N = len(v)
        self.node_count = N
        self.x = wp.array(v, dtype=wp.vec3, device=device)
        self.v = wp.zeros(N, dtype=wp.vec3, device=device)
        self.tri_indices = wp.array(t.reshape(-1), dtype=wp.int32, device=device)
        self.node_solid_mass = wp.full(N, 1e-3, dtype=wp.float32, device=device)
        self.node_liquid_mass = wp.zeros(N, dtype=wp.float32, device=device)
        self.node_saturation = wp.zeros(N, dtype=wp.float32, device=device)
        self.external_force = wp.zeros(N, dtype=wp.vec3, device=device)
        self.cloth_ranges = [(c.name, 0, N, 0, len(t))]


class StubLiquid:
    def __init__(self, scene, positions=(), velocities=None, masses=None, device=DEVICE):
        C = scene.liquid.capacity
        r0 = scene.liquid.particle_radius
        m0 = scene.liquid.nominal_mass
        n = len(positions)
        x = np.zeros((C, 3), np.float32)
        v = np.zeros((C, 3), np.float32)
        m = np.zeros(C, np.float32)
        if n:
            x[:n] = np.asarray(positions, np.float32)
            if velocities is not None:
                v[:n] = np.asarray(velocities, np.float32)
            m[:n] = m0 if masses is None else np.asarray(masses, np.float32)
        self.x = wp.array(x, dtype=wp.vec3, device=device)
        self.v = wp.array(v, dtype=wp.vec3, device=device)
        self.mass = wp.array(m, dtype=wp.float32, device=device)
        rad = np.where(m > 0, r0 * np.cbrt(np.maximum(m, 0) / m0), r0).astype(np.float32)
        self.radius = wp.array(rad, dtype=wp.float32, device=device)
        self.ids = wp.array(np.arange(C, dtype=np.int32), dtype=wp.int32, device=device)
        self.density = wp.full(C, scene.liquid.rest_density, dtype=wp.float32, device=device)
        self.count = wp.array([n], dtype=wp.int32, device=device)
        self.next_id = wp.array([n], dtype=wp.int32, device=device)
        self.remove_flag = wp.zeros(C, dtype=wp.int32, device=device)
        self.drip_age = wp.full(C, -1.0, dtype=wp.float32, device=device)
        self.emitted_mass = wp.array([float(m[:n].astype(np.float64).sum())], dtype=wp.float64, device=device)
        self.killed_mass = wp.zeros(1, dtype=wp.float64, device=device)
        self.pore_force = None

    def set_pore_particles(self, pore_x, pore_v, pore_volume, compute_volume=True):
        self.pore_x, self.pore_v, self.pore_volume = pore_x, pore_v, pore_volume
        self.pore_force = wp.zeros(pore_x.shape[0], dtype=wp.vec3, device=pore_x.device)

    def compact(self):
        """Host-side compaction (tests only): drop flagged particles."""
        n = int(self.count.numpy()[0])
        keep = np.nonzero(self.remove_flag.numpy()[:n] == 0)[0]
        for name in ("x", "v", "mass", "radius", "ids", "density", "drip_age"):
            a = getattr(self, name)
            h = a.numpy()
            h[: len(keep)] = h[keep]
            a.assign(h)
        self.remove_flag.zero_()
        self.count.assign(np.array([len(keep)], np.int32))

    def active(self, name):
        n = int(self.count.numpy()[0])
        return getattr(self, name).numpy()[:n]


def build(scene, positions=(), velocities=None, masses=None):
    from wick.solver.coupling.coupler import Coupler

    cloth = StubCloth(scene)
    liquid = StubLiquid(scene, positions, velocities, masses)
    coupler = Coupler(scene, liquid, cloth, DEVICE)
    return coupler, liquid, cloth
