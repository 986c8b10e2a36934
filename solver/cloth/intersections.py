"""Cloth self-intersection count: a check of what the collision response promises.

Bridson et al. 2002 keep the cloth free of self-intersections: a move that the contact
passes cannot make collision-free is reverted by the fail-safe (collisions_bridson2002.py).
This module counts what got through anyway, on the device, for benchmarks and tests: the
(edge, triangle) pairs without a shared node where the edge's segment crosses the triangle
(the same test as the float64 brute force of tests/cloth_helpers.py, in float64 too), with the
candidates from a BVH over the triangles' boxes at the positions counted.

`SelfIntersectionCounter(tri_indices, edges, node_count, device)` allocates its BVH once
(boxes, tree, one counter); `count(x)` refits it to x and returns the number of crossing
pairs (one host read). It is a diagnostic, never part of a substep.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ..build_options import module_options

wp.set_module_options(module_options("ccd"))  # forward-only kernels; fast math per WICK_FAST_MATH


@wp.kernel
def _tri_boxes(x: wp.array(dtype=wp.vec3), tri: wp.array(dtype=wp.int32), pad: float,
               lower: wp.array(dtype=wp.vec3), upper: wp.array(dtype=wp.vec3)):
    t = wp.tid()
    a = x[tri[3 * t]]
    b = x[tri[3 * t + 1]]
    c = x[tri[3 * t + 2]]
    lower[t] = wp.min(wp.min(a, b), c) - wp.vec3(pad)
    upper[t] = wp.max(wp.max(a, b), c) + wp.vec3(pad)


@wp.func
def _d(v: wp.vec3):
    return wp.vec3d(wp.float64(v[0]), wp.float64(v[1]), wp.float64(v[2]))


@wp.kernel
def _count_crossings(x: wp.array(dtype=wp.vec3), tri: wp.array(dtype=wp.int32), edges: wp.array(dtype=wp.vec2i),
                     bvh: wp.uint64, pad: float, count: wp.array(dtype=wp.int32)):
    """Edge e against the triangles whose boxes its box overlaps: +1 per crossing pair
    (float64: dp dq < 0 on the triangle's plane, the crossing point strictly inside)."""
    e = wp.tid()
    i0 = edges[e][0]
    i1 = edges[e][1]
    pf = x[i0]
    qf = x[i1]
    lo = wp.min(pf, qf) - wp.vec3(pad)
    hi = wp.max(pf, qf) + wp.vec3(pad)
    p = _d(pf)
    q = _d(qf)
    query = wp.bvh_query_aabb(bvh, lo, hi)
    t = int(0)
    zero = wp.float64(0.0)
    while wp.bvh_query_next(query, t):
        ia = tri[3 * t]
        ib = tri[3 * t + 1]
        ic = tri[3 * t + 2]
        if ia == i0 or ia == i1 or ib == i0 or ib == i1 or ic == i0 or ic == i1:
            continue
        a = _d(x[ia])
        b = _d(x[ib])
        c = _d(x[ic])
        n = wp.cross(b - a, c - a)
        dp = wp.dot(p - a, n)
        dq = wp.dot(q - a, n)
        if dp * dq < zero:
            r = p + (dp / (dp - dq)) * (q - p)
            s1 = wp.dot(wp.cross(b - a, r - a), n)
            s2 = wp.dot(wp.cross(c - b, r - b), n)
            s3 = wp.dot(wp.cross(a - c, r - c), n)
            if (s1 > zero and s2 > zero and s3 > zero) or (s1 < zero and s2 < zero and s3 < zero):
                wp.atomic_add(count, 0, 1)


class SelfIntersectionCounter:
    """Crossing (edge, triangle) pairs of one cloth mesh (all cloths of a ClothSolver), on its device."""

    PAD = 1.0e-6
    """Box padding [m]: a crossing edge always overlaps the crossed triangle's box; the pad
    only keeps float32 box rounding from dropping a pair that touches a box face."""

    def __init__(self, tri_indices, edges, node_count: int, device=None):
        self.device = wp.get_device(device)
        tri = tri_indices if isinstance(tri_indices, wp.array) else wp.array(
            np.asarray(tri_indices, np.int32).reshape(-1), dtype=wp.int32, device=self.device)
        self.tri = tri
        """Triangle node indices, int32[3 T]."""
        e = np.asarray(edges.numpy() if isinstance(edges, wp.array) else edges, np.int32).reshape(-1, 2)
        self.edges = wp.array(e, dtype=wp.vec2i, device=self.device)
        """Mesh edges (node pairs), vec2i[E]."""
        self.tri_count = int(tri.shape[0]) // 3
        self.node_count = int(node_count)
        self.lower = wp.zeros(max(self.tri_count, 1), dtype=wp.vec3, device=self.device)
        """Triangle boxes, lower corners [m], vec3[T]."""
        self.upper = wp.zeros(max(self.tri_count, 1), dtype=wp.vec3, device=self.device)
        """Triangle boxes, upper corners [m], vec3[T]."""
        self.hits = wp.zeros(1, dtype=wp.int32, device=self.device)
        """Crossing pairs of the last count, int32[1]."""
        self.bvh = None

    def count(self, x: wp.array) -> int:
        """Crossing (edge, triangle) pairs without a shared node at positions x (vec3[N], [m])."""
        if self.tri_count == 0 or self.edges.shape[0] == 0:
            return 0
        d = self.device
        wp.launch(_tri_boxes, dim=self.tri_count, device=d, inputs=[x, self.tri, self.PAD],
                  outputs=[self.lower, self.upper])
        if self.bvh is None:
            self.bvh = wp.Bvh(self.lower, self.upper)
        else:
            self.bvh.refit()
        self.hits.zero_()
        wp.launch(_count_crossings, dim=self.edges.shape[0], device=d,
                  inputs=[x, self.tri, self.edges, self.bvh.id, self.PAD], outputs=[self.hits])
        return int(self.hits.numpy()[0])
