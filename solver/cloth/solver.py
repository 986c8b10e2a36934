"""Cloth solver: all cloths of a scene in one node array (skeleton, being filled in)."""

from __future__ import annotations

import numpy as np
import warp as wp

from ..spec import SceneSpec


class ClothSolver:
    """Projective-dynamics cloth (Wang 2015 Jacobi + Chebyshev) with Bridson 2002 collisions."""

    def __init__(self, scene: SceneSpec, device=None, colliders=None):
        self.scene = scene
        self.device = wp.get_device(device)
        self.cloth_ranges = []
        xs, tris, masses, vels, sats = [], [], [], [], []
        n0 = t0 = 0
        for c in scene.cloths:
            v = np.asarray(c.vertices, np.float32).reshape(-1, 3)
            t = np.asarray(c.triangles, np.int32).reshape(-1, 3)
            self.cloth_ranges.append((c.name, n0, n0 + len(v), t0, t0 + len(t)))
            xs.append(v)
            tris.append(t + n0)
            a = 0.5 * np.linalg.norm(np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]]), axis=1)
            m = np.zeros(len(v), np.float64)
            for k in range(3):
                np.add.at(m, t[:, k], a / 3.0)
            masses.append((m * c.material.areal_density).astype(np.float32))
            vels.append(np.tile(np.asarray(c.initial_velocity, np.float32), (len(v), 1)))
            sats.append(np.full(len(v), c.initial_saturation, np.float32))
            n0 += len(v)
            t0 += len(t)
        self.node_count = n0
        self.tri_count = t0
        N = max(n0, 0)
        d = self.device
        cat3 = lambda a: np.concatenate(a).astype(np.float32) if a else np.zeros((0, 3), np.float32)
        self.x = wp.array(cat3(xs), dtype=wp.vec3, device=d)
        """Node positions [m], shape [N], vec3."""
        self.v = wp.array(cat3(vels), dtype=wp.vec3, device=d)
        """Node velocities [m/s], shape [N], vec3."""
        self.tri_indices = wp.array(
            np.concatenate(tris).reshape(-1).astype(np.int32) if tris else np.zeros(0, np.int32), dtype=wp.int32, device=d
        )
        """Triangle node indices, shape [3T], int32."""
        self.node_solid_mass = wp.array(np.concatenate(masses) if masses else np.zeros(0, np.float32), dtype=wp.float32, device=d)
        """Solid mass per node [kg], shape [N], float32."""
        self.node_liquid_mass = wp.zeros(N, dtype=wp.float32, device=d)
        """Absorbed liquid mass per node [kg], shape [N], float32 (filled by the coupler)."""
        self.external_force = wp.zeros(N, dtype=wp.vec3, device=d)
        """External force per node [N], shape [N], vec3 (added by the coupler, cleared after step)."""
        self.node_saturation = wp.array(np.concatenate(sats) if sats else np.zeros(0, np.float32), dtype=wp.float32, device=d)
        """Node saturation s_n [-], shape [N], float32 (written by the coupler)."""
        self.contact_adhesion = wp.zeros(N, dtype=wp.float32, device=d)
        """Wet contact adhesion per node [N], shape [N], float32 (zero for now)."""

    def update_control(self, t: float):
        if self.node_count == 0:
            return

    def step(self, dt: float):
        if self.node_count == 0:
            return
        x = self.x.numpy()
        v = self.v.numpy()
        f = self.external_force.numpy()
        m = self.node_solid_mass.numpy() + self.node_liquid_mass.numpy()
        v += dt * (np.asarray(self.scene.gravity, np.float32) + f / np.maximum(m, 1e-12)[:, None])
        x += dt * v
        self.x.assign(x)
        self.v.assign(v)
        self.external_force.zero_()

    def topology(self) -> dict:
        tri = self.tri_indices.numpy().reshape(-1, 3)
        out = {}
        for name, n0, n1, t0, t1 in self.cloth_ranges:
            t = tri[t0:t1] - n0
            out[name] = (np.full(len(t), 3, np.int32), t.reshape(-1).astype(np.int32))
        return out

    def frame_state(self) -> dict:
        if self.node_count == 0:
            return {}
        x = self.x.numpy()
        v = self.v.numpy()
        s = self.node_saturation.numpy()
        a = self.contact_adhesion.numpy()
        out = {}
        for name, n0, n1, t0, t1 in self.cloth_ranges:
            out[f"cloth_{name}_points"] = x[n0:n1].copy()
            out[f"cloth_{name}_velocities"] = v[n0:n1].copy()
            out[f"cloth_{name}_normals"] = np.zeros((n1 - n0, 3), np.float32)
            out[f"cloth_{name}_wetness"] = s[n0:n1].copy()
            out[f"cloth_{name}_contact_adhesion"] = a[n0:n1].copy()
        return out

    def state_dict(self) -> dict:
        if self.node_count == 0:
            return {}
        return {
            "x": self.x.numpy(),
            "v": self.v.numpy(),
            "node_liquid_mass": self.node_liquid_mass.numpy(),
            "node_saturation": self.node_saturation.numpy(),
            "contact_adhesion": self.contact_adhesion.numpy(),
        }

    def load_state_dict(self, d: dict):
        if self.node_count == 0:
            return
        for k in ("x", "v", "node_liquid_mass", "node_saturation", "contact_adhesion"):
            if k in d:
                getattr(self, k).assign(np.asarray(d[k]))
