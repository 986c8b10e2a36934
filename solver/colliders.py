"""Animated rigid/deforming colliders, concatenated in one triangle mesh on the device.

`ColliderSet` is shared by the liquid (Akinci 2012 boundary particles ride on the mesh through
barycentric weights) and the cloth (collisions against `mesh`). It only needs colliders whose
`vertices`/`triangles` are filled (`wick.io.sampling.prepare_scene` triangulates analytic
shapes).

Animation: per collider either `transforms` [S, 4, 4] (row-vector convention, as in USD:
p' = p @ M[:3, :3] + M[3, :3], applied to the rest vertices) or `points` [S, V, 3] (per-sample
positions, constant topology), at `sample_times` [S]. `update(t)` interpolates linearly
between the two samples around t (clamped outside the sampled range) and sets the vertex
velocities to the finite difference of those two samples (zero outside the range, zero for
static colliders).
"""

from __future__ import annotations

import numpy as np
import warp as wp
from .build_options import module_options
from .host_copies import HostStaging

wp.set_module_options(module_options("ccd"))  # forward-only kernels; fast math per WICK_FAST_MATH

__all__ = ["ColliderSet", "interpolate_transform_vertices", "interpolate_point_samples",
           "eval_mesh_samples"]


@wp.kernel
def interpolate_transform_vertices(
    rest: wp.array(dtype=wp.vec3),
    start: int,
    a0: wp.mat33, b0: wp.vec3,
    a1: wp.mat33, b1: wp.vec3,
    alpha: float,
    inv_dt: float,
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
):
    """x = lerp(p @ A0 + b0, p @ A1 + b1, alpha), v = (p1 - p0) * inv_dt for one collider's
    vertices [start, start + dim). Row-vector convention: (p @ A)_j = sum_i p_i A_ij."""
    tid = wp.tid()
    i = start + tid
    p = rest[i]
    p0 = wp.transpose(a0) @ p + b0
    p1 = wp.transpose(a1) @ p + b1
    x[i] = p0 + alpha * (p1 - p0)
    v[i] = (p1 - p0) * inv_dt


@wp.kernel
def interpolate_point_samples(
    samples: wp.array2d(dtype=wp.vec3),
    s0: int, s1: int,
    start: int,
    alpha: float,
    inv_dt: float,
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
):
    """Per-vertex sample interpolation for one collider (samples [S, Vc])."""
    tid = wp.tid()
    p0 = samples[s0, tid]
    p1 = samples[s1, tid]
    x[start + tid] = p0 + alpha * (p1 - p0)
    v[start + tid] = (p1 - p0) * inv_dt


@wp.kernel
def eval_mesh_samples(
    face: wp.array(dtype=wp.int32),
    bary: wp.array(dtype=wp.vec3),
    tri: wp.array(dtype=wp.int32),
    verts: wp.array(dtype=wp.vec3),
    vels: wp.array(dtype=wp.vec3),
    out_offset: int,
    out_x: wp.array(dtype=wp.vec3),
    out_v: wp.array(dtype=wp.vec3),
):
    """Positions/velocities of surface samples: x = sum_k bary_k verts[tri[3 f + k]]."""
    tid = wp.tid()
    f = face[tid]
    w = bary[tid]
    i0 = tri[3 * f + 0]
    i1 = tri[3 * f + 1]
    i2 = tri[3 * f + 2]
    out_x[out_offset + tid] = w[0] * verts[i0] + w[1] * verts[i1] + w[2] * verts[i2]
    out_v[out_offset + tid] = w[0] * vels[i0] + w[1] * vels[i1] + w[2] * vels[i2]


def _bracket(times: np.ndarray, t: float):
    """(s0, s1, alpha, inv_dt) of the sample segment used at time t.

    The segment is the one that *ends* at or after t (searchsorted 'left'), so a substep that
    moves the colliders to t + dt uses the motion of [t, t + dt]."""
    S = times.shape[0]
    if S == 1 or t <= times[0]:
        return 0, 0, 0.0, 0.0
    if t >= times[-1]:
        return S - 1, S - 1, 0.0, 0.0
    k = int(np.searchsorted(times, t, side="left"))
    k = min(max(k, 1), S - 1)
    t0, t1 = float(times[k - 1]), float(times[k])
    span = t1 - t0
    if span <= 0.0:
        return k, k, 0.0, 0.0
    return k - 1, k, (t - t0) / span, 1.0 / span


class ColliderSet:
    """All colliders concatenated in one device triangle mesh.

    Per collider `c` in `ranges`: (name, v_start, v_end, t_start, t_end)."""

    def __init__(self, colliders: list, device=None):
        self.device = wp.get_device(device)
        self._staging = None
        """Pinned host buffers of frame_state (host_copies.HostStaging), made by its first call."""
        self.colliders = list(colliders)
        verts, tris, tri_col, fric, thick = [], [], [], [], []
        self.ranges = []
        """(name, vertex_start, vertex_end, tri_start, tri_end) per collider."""
        v0 = 0
        t0 = 0
        for ci, c in enumerate(self.colliders):
            if c.vertices is None or c.triangles is None:
                raise ValueError(
                    f"collider {c.name!r} ({c.kind}) has no triangle mesh; run "
                    "wick.io.sampling.prepare_scene(scene) before building the solver")
            cv = np.asarray(c.vertices, np.float32).reshape(-1, 3)
            ct = np.asarray(c.triangles, np.int32).reshape(-1, 3)
            verts.append(cv)
            tris.append(ct + v0)
            tri_col.append(np.full(ct.shape[0], ci, np.int32))
            fric.append(np.full(ct.shape[0], c.friction, np.float32))
            thick.append(np.full(ct.shape[0], c.thickness, np.float32))
            self.ranges.append((c.name, v0, v0 + cv.shape[0], t0, t0 + ct.shape[0]))
            v0 += cv.shape[0]
            t0 += ct.shape[0]
        self.vertex_count = v0
        """Total vertex count V [count]."""
        self.triangle_count = t0
        """Total triangle count T [count]."""
        rest = np.concatenate(verts) if verts else np.zeros((0, 3), np.float32)
        tri_np = np.concatenate(tris) if tris else np.zeros((0, 3), np.int32)
        d = self.device
        self.rest_vertices = wp.array(rest, dtype=wp.vec3, device=d)
        """Rest vertex positions [m], vec3[V] (the samples' transforms apply to these)."""
        self.vertices = wp.array(rest, dtype=wp.vec3, device=d)
        """Current vertex positions [m], vec3[V]."""
        self.velocities = wp.zeros(v0, dtype=wp.vec3, device=d)
        """Current vertex velocities [m/s], vec3[V] (finite difference of the samples)."""
        self.triangles = wp.array(tri_np.reshape(-1), dtype=wp.int32, device=d)
        """Triangle vertex indices (global), int32[3T] flattened."""
        self.tri_collider = wp.array(np.concatenate(tri_col) if tri_col else np.zeros(0, np.int32),
                                     dtype=wp.int32, device=d)
        """Collider index of each triangle, int32[T]."""
        self.tri_friction = wp.array(np.concatenate(fric) if fric else np.zeros(0, np.float32),
                                     dtype=wp.float32, device=d)
        """Friction coefficient of each triangle [-], float32[T]."""
        self.tri_thickness = wp.array(np.concatenate(thick) if thick else np.zeros(0, np.float32),
                                      dtype=wp.float32, device=d)
        """Contact offset of each triangle [m], float32[T]."""
        self.mesh = None
        """`wp.Mesh` over `vertices`/`triangles` (with `velocities`), refit by `update`; None
        when there are no triangles."""
        if t0 > 0:
            self.mesh = wp.Mesh(points=self.vertices, indices=self.triangles,
                                velocities=self.velocities)

        # animation data on the device
        self._anim = []
        for ci, c in enumerate(self.colliders):
            name, vs, ve, _, _ = self.ranges[ci]
            if c.sample_times is None:
                self._anim.append(None)
                continue
            times = np.asarray(c.sample_times, np.float64).reshape(-1)
            if c.points is not None:
                pts = np.asarray(c.points, np.float32).reshape(times.shape[0], ve - vs, 3)
                self._anim.append(("points", times, wp.array(pts, dtype=wp.vec3, device=d)))
            elif c.transforms is not None:
                m = np.asarray(c.transforms, np.float64).reshape(times.shape[0], 4, 4)
                self._anim.append(("transforms", times, m))
            else:
                self._anim.append(None)
        self.animated = any(a is not None for a in self._anim)
        """True when at least one collider has time samples [bool]."""
        self.time = None
        """Time of the last `update` [s] (None before the first)."""
        if self.animated:
            self.update(0.0)

    # ----------------------------------------------------------------------------------
    def update(self, t: float):
        """Move every animated collider to time t [s] and refit `mesh`."""
        d = self.device
        for ci, a in enumerate(self._anim):
            if a is None:
                continue
            _, vs, ve, _, _ = self.ranges[ci]
            n = ve - vs
            if n == 0:
                continue
            kind, times, data = a
            s0, s1, alpha, inv_dt = _bracket(times, float(t))
            if kind == "points":
                wp.launch(interpolate_point_samples, dim=n,
                          inputs=[data, s0, s1, vs, float(alpha), float(inv_dt)],
                          outputs=[self.vertices, self.velocities], device=d)
            else:
                m0, m1 = data[s0], data[s1]
                wp.launch(interpolate_transform_vertices, dim=n,
                          inputs=[self.rest_vertices, vs,
                                  wp.mat33(m0[:3, :3].astype(np.float32)), wp.vec3(*m0[3, :3]),
                                  wp.mat33(m1[:3, :3].astype(np.float32)), wp.vec3(*m1[3, :3]),
                                  float(alpha), float(inv_dt)],
                          outputs=[self.vertices, self.velocities], device=d)
        if self.mesh is not None and self.animated:
            self.mesh.refit()
        self.time = float(t)

    def eval_samples(self, face: wp.array, bary: wp.array, out_x: wp.array, out_v: wp.array,
                     out_offset: int = 0):
        """Write positions [m] / velocities [m/s] of surface samples (global face index, vec3
        barycentric weights) into out_x/out_v starting at `out_offset`."""
        n = face.shape[0]
        if n == 0:
            return
        wp.launch(eval_mesh_samples, dim=n,
                  inputs=[face, bary, self.triangles, self.vertices, self.velocities, out_offset],
                  outputs=[out_x, out_v], device=self.device)

    def frame_state(self) -> dict:
        """Host copies: `collider_<name>_points` float32[Vc, 3] per collider."""
        out = {}
        if self.vertex_count == 0:
            return out
        if self._staging is None:
            self._staging = HostStaging(self.device)
        return self.frame_state_from(self._staging.fetch(self.frame_state_reads()))

    def frame_state_reads(self) -> dict:
        """What `frame_state` copies, as (array, count) by name."""
        return {"x": (self.vertices, self.vertex_count)} if self.vertex_count else {}

    def frame_state_from(self, host: dict) -> dict:
        """`frame_state` from the host copies of `frame_state_reads`."""
        out = {}
        if self.vertex_count == 0:
            return out
        x = host["x"]  # (this output's own)
        for name, vs, ve, _, _ in self.ranges:
            out[f"collider_{name}_points"] = x[vs:ve]
        return out
