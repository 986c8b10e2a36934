"""Cloth collisions after Bridson, Fedkiw & Anderson 2002 ("Robust treatment of collisions,
contact and friction for cloth animation").

The PD solve proposes end-of-substep positions x1 from the (collision-free) start positions
x0. `BridsonCollisions.resolve(x0, x1, h)` then, at most `collision.iterations` times (the
loop stops after an iteration that moves no node: the next one would get the same input):

* refits swept bounding-volume hierarchies (`wp.Bvh` over the boxes of every triangle from x0
  to x1; each query grows its own box by the reach it needs; the cloth edge-edge test takes
  its candidates from the triangle BVH too, each edge through the triangle that owns it) of
  the cloth and of the colliders (whose vertices move from their previous to their current
  position during the substep);
* before every continuous test, a distance cull (CCD_CULL_MARGIN: pairs that cannot meet in
  the substep skip the cubic);
* cloth vertex vs collider triangle: continuous test (the earliest time in [0, 1] at which
  the moving vertex is coplanar with, and within eta of, the moving triangle: the cubic of
  Bridson 2002 sec. 6.4) then proximity repulsion within the thickness at the end positions
  (closest point on the collider `wp.Mesh`), with Coulomb friction on the relative tangential
  displacement (|delta_t| <= mu |delta_n|, Bridson 2002 sec. 7.2);
* cloth edge vs collider edge (COLLIDER_EDGE_EDGE; unique collider edges in their own swept
  BVH): earliest continuous edge-edge hit (sec. 6.4), else proximity within the thickness at
  the end positions; the correction (with the same friction) moves only the cloth edge's two
  nodes, so a sharp collider edge cannot pass between cloth vertices;
* cloth vs cloth: vertex-triangle proximity (repulsion to the thickness, sec. 7.2) and
  continuous vertex-triangle and edge-edge tests (sec. 6.4) whose response is an inelastic
  impulse distributed with the barycentric weights and inverse masses (sec. 7.1-7.3), all
  corrections of one pass averaged per node (Jacobi) so the pass runs in parallel;

and finally runs the fail-safe (in the spirit of sec. 7.4, with reverting instead of rigid
impact zones): while any continuous cloth-cloth collision remains in x0 -> x1, the vertices
involved are put back to their (intersection-free) start positions, which removes their
motion; after `FAILSAFE_PASSES` passes every cloth node is reverted. Vertices that still end
inside a collider are projected out to the thickness. Pinned nodes never move.

Nothing in `resolve` reads the device: the fail-safe's "while a collision remains" is a
device flag (device_loops.run_while: a conditional graph node while a CUDA graph is being
recorded, else FAILSAFE_PASSES + 1 passes whose kernels return at once after the loop ended),
its counters live on the device (`failsafe_counts`, read by `stats()`); the collision
iterations are such a device loop as well (`resolve_active`), and static colliders skip the
per-substep box refit. With CollisionParams.skip_unchanged_refits a cloth triangle BVH whose
leaf boxes are those of its last refit is not refit (a stale flag per BVH, raised by the box
kernel where a box changed, tested by a conditional node: the fail-safe pass after a collision
iteration that moved nothing skips both of its refits). So the whole substep can be recorded in a CUDA graph. The averaged self-collision corrections of a pass
are applied by the next collider pass (same arithmetic, one launch less per pass), and every
contact test of a pass that only reads positions is one of two launches (`vertex_contacts`:
vertex-triangle; `edge_contacts`: edge-edge, edge vs collider edge, the fail-safe's static
test): a collision iteration is 5 launches + 1 refit, a fail-safe pass too (docs/cloth.md,
"Cost per substep").

Incremental passes (CollisionParams.incremental, the default): after the substep's first
contact pass only the pairs with a dirty node are tested (`BridsonCollisions.dirty`: the end
position changed since the last pass, or a pair of it had a hit or a correction there),
through a second BVH of the dirty triangles for the clean queries. A pair of clean nodes
would repeat its last test bit for bit, which found nothing, so the result is exactly the
full one (docs/cloth.md, "Incremental contact passes").

The static test in the collision iterations (CollisionParams.static_test_in_iterations, the
default; twelfth session): the collision iterations' edge walk also runs the fail-safe's
static edge-triangle test (static_pair) on the pairs it tests, and a hit flags its five
nodes, so they are dirty in the next pass. By the same argument as the incremental passes, a
pair whose five nodes are clean at the fail-safe's first pass repeats its last static test,
which found nothing; so that pass tests only the pairs with a dirty node (its later passes
always did), and where no node is dirty the fail-safe does not run at all (arm_failsafe). The
same fail-safe, bit for bit on the CPU (tests/test_cloth_collisions.py).
"""

from __future__ import annotations

import numpy as np
import warp as wp
from ..build_options import module_options

from ..determinism import CONTACT_RECORDS, raise_record_bound
from ..streams import run_beside, side_stream
from .constraints import unique_edges
from .device_loops import BLOCK_DIMS, check_block_dim, run_if, run_while

wp.set_module_options(module_options("ccd", max_unroll=1))  # forward-only kernels; fast math per WICK_FAST_MATH
"""No loop of this module is unrolled: unrolled, the three root intervals of the continuous
tests (vf_ccd, ee_ccd) and the three owned edges of a BVH hit inflated the edge tests to 255
registers per thread with spills (162 without, as read from the sm_90 cubin); a thread
walking a BVH needs warps to hide its memory latency more than it needs unrolled loops."""

LAUNCH_BLOCK_DIMS = BLOCK_DIMS
"""Block sizes besides 256 of `edge_contacts` (CollisionParams.edge_block_dim) and of the vertex
and collider tests (ClothParams.node_block_dim): device_loops.BLOCK_DIMS."""

FAILSAFE_PASSES = 8
"""Revert passes before the whole cloth is reverted for the substep [count]."""
CCD_ETA = 0.1
"""Hit tolerance of the continuous tests, as a fraction of the thickness [-]."""
STATIC_EPS = 0.05
"""Tolerance of the fail-safe's static edge-triangle test, fraction of the thickness [-]."""
CCD_TARGET = 0.5
"""Separation restored by a continuous-collision response, fraction of the thickness [-]."""
RESOLVE_TOL = 0.01
"""Convergence tolerance of the collision iterations, fraction of the thickness [-]: an
iteration "moves" the cloth (and another one follows) only when a contact response asks for
more than RESOLVE_TOL x thickness. Exact float comparison instead ("did any coordinate
change?") never stops while the cloth touches something: re-projecting a resting contact moves
nodes by rounding noise, and Jacobi-averaged stacked contacts converge geometrically (measured
ratio ~0.75 per pass), so every contact ran to the cap (docs/cloth.md, "Cost under heavy
contact"). What is left below the tolerance is taken up by the final collider pass and the next
substep; crossings are caught by the continuous tests and the fail-safe either way."""
CONTACT_RELAX = 1.0
"""Over-relaxation of the averaged (Jacobi) contact corrections [-]: a node with n > 1
corrections moves by min(CONTACT_RELAX, n) / n times their sum (never more than the sum, exactly
the correction when n = 1), as Macklin et al. 2014 average constraint corrections with
successive over-relaxation. Off (1.0): 1.5 halves the iterations of a loaded two-sheet stack
(10 -> 6) but over-relaxes the tangential (friction) part of the collider-edge corrections too,
and a soaked sheet then creeps on a sphere under a sideways push (tests/test_cloth_adhesion.py:
1.4 % of the dry slide instead of 0.24 %)."""
SUPPORT_SCALE = 0.1
"""Inverse-mass factor of a cloth node that rests on a collider in the cloth-cloth responses of
the same iteration [-] (shock propagation, Guendelman, Bridson & Fedkiw 2003 sec. 7: the
collider carries the lower layer, so a layer pressed onto it moves the upper layer instead of
pushing the lower one back into the collider, where the next collider pass would push it out
again). With equal weights a floor-sheet-sheet stack halves its error per iteration at best
(in the tests it needed 12 iterations at rest and more than 16 under load); with 0.1, ~2."""
COLLIDER_EDGE_EDGE = True
"""Test cloth edges against collider edges (proximity + continuous, Bridson 2002 sec. 6.4 /
7.2) so that a sharp collider edge or corner cannot pass between cloth vertices [-]. Read at
every `resolve`; off only to show what the test prevents (tests/test_cloth_collisions.py)."""


# --------------------------------------------------------------------------------------
# geometry helpers
# --------------------------------------------------------------------------------------
@wp.func
def closest_point_triangle(p: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3):
    """Barycentric weights (wa, wb, wc) of the point of triangle abc closest to p (Ericson 5.1.5)."""
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = wp.dot(ab, ap)
    d2 = wp.dot(ac, ap)
    if d1 <= 0.0 and d2 <= 0.0:
        return wp.vec3(1.0, 0.0, 0.0)
    bp = p - b
    d3 = wp.dot(ab, bp)
    d4 = wp.dot(ac, bp)
    if d3 >= 0.0 and d4 <= d3:
        return wp.vec3(0.0, 1.0, 0.0)
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = d1 / (d1 - d3)
        return wp.vec3(1.0 - v, v, 0.0)
    cp = p - c
    d5 = wp.dot(ab, cp)
    d6 = wp.dot(ac, cp)
    if d6 >= 0.0 and d5 <= d6:
        return wp.vec3(0.0, 0.0, 1.0)
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / (d2 - d6)
        return wp.vec3(1.0 - w, 0.0, w)
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return wp.vec3(0.0, 1.0 - w, w)
    denom = 1.0 / wp.max(va + vb + vc, 1.0e-30)
    v = vb * denom
    w = vc * denom
    return wp.vec3(1.0 - v - w, v, w)


@wp.func
def closest_segments(p1: wp.vec3, q1: wp.vec3, p2: wp.vec3, q2: wp.vec3):
    """Parameters (s, t) in [0, 1] of the closest points p1 + s (q1 - p1), p2 + t (q2 - p2) (Ericson 5.1.9)."""
    d1 = q1 - p1
    d2 = q2 - p2
    r = p1 - p2
    a = wp.dot(d1, d1)
    e = wp.dot(d2, d2)
    f = wp.dot(d2, r)
    s = float(0.0)
    t = float(0.0)
    eps = 1.0e-20
    if a <= eps and e <= eps:
        return wp.vec2(0.0, 0.0)
    if a <= eps:
        return wp.vec2(0.0, wp.clamp(f / e, 0.0, 1.0))
    c = wp.dot(d1, r)
    if e <= eps:
        return wp.vec2(wp.clamp(-c / a, 0.0, 1.0), 0.0)
    b = wp.dot(d1, d2)
    den = a * e - b * b
    if den > eps * a * e:
        s = wp.clamp((b * f - c * e) / den, 0.0, 1.0)
    t = (b * s + f) / e
    if t < 0.0:
        t = 0.0
        s = wp.clamp(-c / a, 0.0, 1.0)
    elif t > 1.0:
        t = 1.0
        s = wp.clamp((b - c) / a, 0.0, 1.0)
    return wp.vec2(s, t)


@wp.func
def coplanarity_cubic(e1: wp.vec3, de1: wp.vec3, e2: wp.vec3, de2: wp.vec3, ep: wp.vec3, dep: wp.vec3):
    """Coefficients (a, b, c, d) of f(t) = ((e1 + t de1) x (e2 + t de2)) . (ep + t dep)."""
    c0 = wp.cross(e1, e2)
    c1 = wp.cross(e1, de2) + wp.cross(de1, e2)
    c2 = wp.cross(de1, de2)
    return wp.vec4(wp.dot(c2, dep), wp.dot(c1, dep) + wp.dot(c2, ep), wp.dot(c0, dep) + wp.dot(c1, ep), wp.dot(c0, ep))


@wp.func
def cubic_eval(k: wp.vec4, t: float):
    return ((k[0] * t + k[1]) * t + k[2]) * t + k[3]


@wp.func
def cubic_root_in(k: wp.vec4, t0: float, t1: float):
    """A root of the cubic in [t0, t1] by bisection when the signs at the ends differ, else -1:
    at most 40 halvings, ending once the bracket cannot shrink in float32 (about 24 halvings
    for a root of order 1; the same result as all 40, tests/test_cloth_collisions.py)."""
    f0 = cubic_eval(k, t0)
    f1 = cubic_eval(k, t1)
    if f0 == 0.0:
        return t0
    if (f0 > 0.0 and f1 > 0.0) or (f0 < 0.0 and f1 < 0.0):
        return -1.0
    a = t0
    b = t1
    fa = f0
    for _ in range(40):
        m = 0.5 * (a + b)
        if m == a or m == b:
            # the bracket is two adjacent floats: every later step would leave a, b and fa as
            # they are (fa is never 0 here: f0 = 0 returned t0, and a moves only to a point of
            # the same strict sign), so this ends with the b of all 40 steps, in fewer
            break
        fm = cubic_eval(k, m)
        if (fa <= 0.0 and fm >= 0.0) or (fa >= 0.0 and fm <= 0.0):
            b = m
        else:
            a = m
            fa = fm
    return b


@wp.func
def cubic_intervals(k: wp.vec4):
    """Split points of [0, 1] at the cubic's critical points: (t_a, t_b) with 0 <= t_a <= t_b <= 1."""
    # f'(t) = 3 a t^2 + 2 b t + c
    qa = 3.0 * k[0]
    qb = 2.0 * k[1]
    qc = k[2]
    ta = float(0.0)
    tb = float(0.0)
    if wp.abs(qa) > 1.0e-30:
        disc = qb * qb - 4.0 * qa * qc
        if disc > 0.0:
            sd = wp.sqrt(disc)
            r1 = (-qb - sd) / (2.0 * qa)
            r2 = (-qb + sd) / (2.0 * qa)
            ta = wp.clamp(wp.min(r1, r2), 0.0, 1.0)
            tb = wp.clamp(wp.max(r1, r2), 0.0, 1.0)
    elif wp.abs(qb) > 1.0e-30:
        ta = wp.clamp(-qc / qb, 0.0, 1.0)
        tb = ta
    return wp.vec2(ta, tb)


@wp.func
def vf_ccd(p0: wp.vec3, p1: wp.vec3, a0: wp.vec3, a1: wp.vec3, b0: wp.vec3, b1: wp.vec3, c0: wp.vec3, c1: wp.vec3, eta: float):
    """Earliest t in [0, 1] at which point p meets triangle abc (all moving linearly), else -1."""
    k = coplanarity_cubic(b0 - a0, (b1 - b0) - (a1 - a0), c0 - a0, (c1 - c0) - (a1 - a0), p0 - a0, (p1 - p0) - (a1 - a0))
    sp = cubic_intervals(k)
    result = float(-1.0)
    for seg in range(3):
        if result < 0.0:
            lo = float(0.0)
            hi = float(1.0)
            if seg == 0:
                hi = sp[0]
            elif seg == 1:
                lo = sp[0]
                hi = sp[1]
            else:
                lo = sp[1]
            if hi >= lo:
                t = cubic_root_in(k, lo, hi)
                if t >= 0.0:
                    p = p0 + t * (p1 - p0)
                    a = a0 + t * (a1 - a0)
                    b = b0 + t * (b1 - b0)
                    c = c0 + t * (c1 - c0)
                    w = closest_point_triangle(p, a, b, c)
                    q = w[0] * a + w[1] * b + w[2] * c
                    if wp.length(p - q) <= eta:
                        result = t
    return result


@wp.func
def ee_ccd(p0: wp.vec3, p1: wp.vec3, q0: wp.vec3, q1: wp.vec3, r0: wp.vec3, r1: wp.vec3, s0: wp.vec3, s1: wp.vec3, eta: float):
    """Earliest t in [0, 1] at which edges pq and rs meet (moving linearly), else -1."""
    k = coplanarity_cubic(q0 - p0, (q1 - q0) - (p1 - p0), s0 - r0, (s1 - s0) - (r1 - r0), r0 - p0, (r1 - r0) - (p1 - p0))
    sp = cubic_intervals(k)
    result = float(-1.0)
    for seg in range(3):
        if result < 0.0:
            lo = float(0.0)
            hi = float(1.0)
            if seg == 0:
                hi = sp[0]
            elif seg == 1:
                lo = sp[0]
                hi = sp[1]
            else:
                lo = sp[1]
            if hi >= lo:
                t = cubic_root_in(k, lo, hi)
                if t >= 0.0:
                    p = p0 + t * (p1 - p0)
                    q = q0 + t * (q1 - q0)
                    r = r0 + t * (r1 - r0)
                    s = s0 + t * (s1 - s0)
                    st = closest_segments(p, q, r, s)
                    d = (p + st[0] * (q - p)) - (r + st[1] * (s - r))
                    if wp.length(d) <= eta:
                        result = t
    return result


@wp.func
def max_disp_rel(d0: wp.vec3, d1: wp.vec3, d2: wp.vec3, d3: wp.vec3):
    """How much the distance between two linearly moving primitives can shrink over the
    substep, at most [m]. In the frame that translates with corner displacement d0, every
    point of one primitive moves by at most |d1 - d0| and every point of the other by at
    most max(|d2 - d0|, |d3 - d0|) (convex combinations of their corners' motion). Edge pq
    vs edge rs: (dp, dq, dr, ds); vertex p vs triangle abc: (da, dp, db, dc)."""
    return wp.length(d1 - d0) + wp.max(wp.length(d2 - d0), wp.length(d3 - d0))


@wp.func
def reach_ccd(h: float, cull: float):
    """Growth of a query box for the continuous tests alone [m]: cull x eta = cull CCD_ETA h,
    at most h. A candidate outside it is farther than that from the query's swept box
    during the whole substep, more than eta (a third of the reach at the default cull), so
    vf_ccd / ee_ccd could never report it (they need the primitives within eta at the
    coplanar time): leaving it out changes no result. The thickness h (the reach before the
    seventh session) brought in the whole neighbouring layer of a folded cloth, which rests
    about h away, only for the cull to reject it pair by pair."""
    return h * wp.min(cull * CCD_ETA, 1.0)


CCD_CULL_MARGIN = 2.0
"""Margin of the continuous tests' distance cull, in units of their tolerance eta [-]: a pair
whose start distance minus max_disp_rel exceeds (1 + CCD_CULL_MARGIN) eta can never come
within eta during the substep, so vf_ccd / ee_ccd (a cubic root search, 40 bisections per
interval) would return -1; the cull skips them. The margin covers float rounding: the culled
pairs are the ones the exact test rejects by far (a flat sheet's coplanar neighbours, the
common case, are 0.7 grid spacings apart and move together)."""


# --------------------------------------------------------------------------------------
# kernels
# --------------------------------------------------------------------------------------
@wp.kernel
def swept_boxes(x0: wp.array(dtype=wp.vec3), x1: wp.array(dtype=wp.vec3), tri: wp.array(dtype=wp.int32),
                edges: wp.array(dtype=wp.vec2i), tri_count: int, edge_count: int, pad: float,
                active: wp.array(dtype=wp.int32),
                tri_lower: wp.array(dtype=wp.vec3), tri_upper: wp.array(dtype=wp.vec3),
                edge_lower: wp.array(dtype=wp.vec3), edge_upper: wp.array(dtype=wp.vec3)):
    """Swept boxes of triangles and edges in one launch (thread k: triangle k and edge k);
    nothing is written when active[0] == 0 (a fail-safe pass after the loop has ended)."""
    k = wp.tid()
    if active[0] == 0:
        return
    if k < tri_count:
        lo = wp.vec3(1.0e30)
        hi = wp.vec3(-1.0e30)
        for j in range(3):
            i = tri[3 * k + j]
            lo = wp.min(lo, wp.min(x0[i], x1[i]))
            hi = wp.max(hi, wp.max(x0[i], x1[i]))
        tri_lower[k] = lo - wp.vec3(pad)
        tri_upper[k] = hi + wp.vec3(pad)
    if k < edge_count:
        a = edges[k][0]
        b = edges[k][1]
        edge_lower[k] = wp.min(wp.min(x0[a], x1[a]), wp.min(x0[b], x1[b])) - wp.vec3(pad)
        edge_upper[k] = wp.max(wp.max(x0[a], x1[a]), wp.max(x0[b], x1[b])) + wp.vec3(pad)


@wp.func
def box_differs(lo: wp.vec3, hi: wp.vec3, b_lo: wp.vec3, b_hi: wp.vec3):
    """Does box (lo, hi) differ from box (b_lo, b_hi) in any coordinate?"""
    return (lo[0] != b_lo[0] or lo[1] != b_lo[1] or lo[2] != b_lo[2]
            or hi[0] != b_hi[0] or hi[1] != b_hi[1] or hi[2] != b_hi[2])


@wp.kernel
def swept_tri_boxes_if(x0: wp.array(dtype=wp.vec3), x1: wp.array(dtype=wp.vec3), tri: wp.array(dtype=wp.int32),
                       pad: float, active: wp.array(dtype=wp.int32), incremental: int,
                       dirty: wp.array(dtype=wp.int32), lower: wp.array(dtype=wp.vec3),
                       upper: wp.array(dtype=wp.vec3), dirty_lower: wp.array(dtype=wp.vec3),
                       dirty_upper: wp.array(dtype=wp.vec3), lists: int, margin: float,
                       x0_ref: wp.array(dtype=wp.vec3), x_ref: wp.array(dtype=wp.vec3),
                       list_need: wp.array(dtype=wp.int32), track: int, stale: wp.array(dtype=wp.int32)):
    """Swept boxes of the cloth triangles (x0 -> x1, grown by pad); nothing when active[0] == 0.
    incremental != 0: also the boxes of the dirty triangles (a node with dirty[i] = 1, see
    BridsonCollisions.dirty) in dirty_lower / dirty_upper, an empty box (lower > upper, which
    no query overlaps) for the others: the dirty-triangle BVH.
    lists != 0 (CollisionParams.candidate_lists): list_need[0] = 1 when the candidate lists
    must be built in this pass: a node whose start or end position is outside the box of its
    sweep at the last build (x0_ref -> x_ref) grown by `margin`, in this substep or an earlier one.
    track != 0 (CollisionParams.skip_unchanged_refits): stale[0] = 1 where a box of `lower` /
    `upper` changed, stale[1] = 1 where one of the dirty boxes did (left as they are otherwise;
    BridsonCollisions._refit clears them): a BVH whose leaves are the boxes of its last refit
    needs no refit (min / max unions of the same boxes)."""
    t = wp.tid()
    if active[0] == 0:
        return
    lo = wp.vec3(1.0e30)
    hi = wp.vec3(-1.0e30)
    d = int(0)
    for k in range(3):
        i = tri[3 * t + k]
        a = x0[i]
        b = x1[i]
        lo = wp.min(lo, wp.min(a, b))
        hi = wp.max(hi, wp.max(a, b))
        if incremental != 0:
            d = d | dirty[i]
        if lists != 0:
            r0 = x0_ref[i]
            r1 = x_ref[i]
            rlo = wp.min(r0, r1) - wp.vec3(margin)
            rhi = wp.max(r0, r1) + wp.vec3(margin)
            if not (boxes_overlap(a, a, rlo, rhi) and boxes_overlap(b, b, rlo, rhi)):
                list_need[0] = 1
    blo = lo - wp.vec3(pad)
    bhi = hi + wp.vec3(pad)
    if track != 0:
        if box_differs(lower[t], upper[t], blo, bhi):
            stale[0] = 1
    lower[t] = blo
    upper[t] = bhi
    if incremental != 0:
        dlo = wp.vec3(1.0e30)
        dhi = wp.vec3(-1.0e30)
        if d != 0:
            dlo = blo
            dhi = bhi
        if track != 0:
            if box_differs(dirty_lower[t], dirty_upper[t], dlo, dhi):
                stale[1] = 1
        dirty_lower[t] = dlo
        dirty_upper[t] = dhi


def owned_triangle_edges(tri: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """int32[T, 3]: the ids (rows of `edges`, sorted node pairs) of the edges (v0, v1),
    (v1, v2), (v2, v0) of each triangle, -1 where an earlier triangle already owns the edge."""
    tri = np.asarray(tri, np.int64).reshape(-1, 3)
    out = np.full((len(tri), 3), -1, np.int32)
    if len(tri) == 0 or len(edges) == 0:
        return out
    nmax = int(max(tri.max(), np.asarray(edges).max())) + 1
    key = np.asarray(edges, np.int64)[:, 0] * nmax + np.asarray(edges, np.int64)[:, 1]
    order = np.argsort(key)
    seen = np.zeros(len(edges), bool)
    for k, (a, b) in enumerate(((0, 1), (1, 2), (2, 0))):
        lo = np.minimum(tri[:, a], tri[:, b])
        hi = np.maximum(tri[:, a], tri[:, b])
        eid = order[np.searchsorted(key[order], lo * nmax + hi)]
        for t in range(len(tri)):  # first triangle (in order) owns the edge
            if not seen[eid[t]]:
                seen[eid[t]] = True
                out[t, k] = eid[t]
    return out


@wp.func
def friction_delta(d_rel: wp.vec3, n: wp.vec3, push: float, mu: float):
    """Change of the relative displacement that Coulomb friction allows: the tangential part
    of d_rel reduced by at most mu * push (Bridson 2002 eq. 15 in displacement form)."""
    dt = d_rel - wp.dot(d_rel, n) * n
    lt = wp.length(dt)
    if lt <= 1.0e-12:
        return wp.vec3(0.0)
    return -dt * (wp.min(lt, mu * push) / lt)


@wp.kernel
def collide_colliders(
    x0: wp.array(dtype=wp.vec3),
    x1: wp.array(dtype=wp.vec3),
    inv_mass_scale: wp.array(dtype=float),
    thickness: wp.array(dtype=float),
    friction: wp.array(dtype=float),
    col_x0: wp.array(dtype=wp.vec3),
    col_x1: wp.array(dtype=wp.vec3),
    col_tri: wp.array(dtype=wp.int32),
    col_thickness: wp.array(dtype=float),
    col_friction: wp.array(dtype=float),
    col_bvh: wp.uint64,
    col_mesh: wp.uint64,
    inside_only: int,
    adhesion_push: wp.array(dtype=float),
    tol: float,
    cull: float,
    relax: float,
    support_scale: float,
    active: wp.array(dtype=wp.int32),
    incremental: int,
    later: wp.array(dtype=wp.int32),
    col_moved: wp.array(dtype=wp.int32),
    flag: wp.array(dtype=wp.int32),
    dirty: wp.array(dtype=wp.int32),
    dx: wp.array(dtype=wp.vec3),
    cnt: wp.array(dtype=float),
    hits: wp.array(dtype=wp.int32),
    changed: wp.array(dtype=wp.int32),
    support: wp.array(dtype=float),
):
    """Cloth vertex vs moving collider triangles: CCD (earliest hit) then proximity at x1.

    incremental != 0 (the collision iterations and the pass after them, with
    CollisionParams.incremental; not the inside-only pass): after the substep's first pass
    (later[0] = 1) a node that got no correction now and that its own last test here left
    where it was (col_moved[i] = 0) is not tested again: the same input, bit for bit, against
    the same collider positions gives the same output, so x1 and support stay as they are.
    col_moved[i] = 1 when this test changed x1[i]. This pass is the last to touch x1 before
    the next contact pass, so it also writes the next pass's dirty[i]: 1 when x1[i] changed
    here (a correction applied, or a collider response) or flag[i] (a hit or correction of
    the last contact pass on a pair of i, BridsonCollisions.flag); flag cleared.

    The node's averaged self-collision corrections of the previous pass (dx / cnt, Jacobi,
    over-relaxed by `relax`) are applied first and the buffers cleared (apply_corrections fused
    into this launch). inside_only = 1: only vertices that end inside a collider are projected
    out (fail-safe). changed[0] = 1 when the collider moved a node by more than tol x its
    thickness; support[i] = support_scale when the node touches the collider, else 1 (the
    cloth-cloth responses of the iteration then treat it as carried, SUPPORT_SCALE); nothing at
    all when active[0] == 0."""
    i = wp.tid()
    if active[0] == 0:
        return
    c_i = cnt[i]
    dn = int(0)
    if incremental != 0:
        dn = flag[i]
        flag[i] = 0
    if c_i > 0.0:
        x1[i] = x1[i] + dx[i] * (wp.min(relax, c_i) / c_i)
        dx[i] = wp.vec3(0.0)
        cnt[i] = 0.0
        dn = 1
    elif incremental != 0:
        if later[0] != 0:
            if col_moved[i] == 0:
                dirty[i] = dn
                return
    support[i] = 1.0
    if inv_mass_scale[i] == 0.0:
        if incremental != 0:
            dirty[i] = dn
        return
    p0 = x0[i]
    p1 = x1[i]
    h = thickness[i]
    if inside_only != 0:
        qi = wp.mesh_query_point(col_mesh, p1, 1.0e6)
        if not qi.result or qi.sign >= 0.0:
            return
    # --- continuous test against the swept collider triangles
    lo = wp.min(p0, p1) - wp.vec3(h)
    hi = wp.max(p0, p1) + wp.vec3(h)
    query = wp.bvh_query_aabb(col_bvh, lo, hi)
    f = int(0)
    t_best = float(2.0)
    f_best = int(-1)
    while wp.bvh_query_next(query, f):
        ia = col_tri[3 * f]
        ib = col_tri[3 * f + 1]
        ic = col_tri[3 * f + 2]
        hh = h + col_thickness[f]
        ca0 = col_x0[ia]
        cb0 = col_x0[ib]
        cc0 = col_x0[ic]
        ca1 = col_x1[ia]
        cb1 = col_x1[ib]
        cc1 = col_x1[ic]
        eta = CCD_ETA * hh
        wq = closest_point_triangle(p0, ca0, cb0, cc0)
        dq = wp.length(p0 - (wq[0] * ca0 + wq[1] * cb0 + wq[2] * cc0))
        if dq - max_disp_rel(ca1 - ca0, p1 - p0, cb1 - cb0, cc1 - cc0) > cull * eta:
            continue  # the cull: vf_ccd would find no hit
        t = vf_ccd(p0, p1, ca0, ca1, cb0, cb1, cc0, cc1, eta)
        if t >= 0.0 and t < t_best:
            t_best = t
            f_best = f
    if f_best >= 0:
        ia = col_tri[3 * f_best]
        ib = col_tri[3 * f_best + 1]
        ic = col_tri[3 * f_best + 2]
        hh = h + col_thickness[f_best]
        a0 = col_x0[ia]
        b0 = col_x0[ib]
        c0 = col_x0[ic]
        n0 = wp.normalize(wp.cross(b0 - a0, c0 - a0))
        w0 = closest_point_triangle(p0, a0, b0, c0)
        side = wp.sign(wp.dot(p0 - (w0[0] * a0 + w0[1] * b0 + w0[2] * c0), n0))
        if side == 0.0:
            side = 1.0
        a1 = col_x1[ia]
        b1 = col_x1[ib]
        c1 = col_x1[ic]
        n1 = wp.normalize(wp.cross(b1 - a1, c1 - a1)) * side
        tt = t_best
        pt = p0 + tt * (p1 - p0)
        w = closest_point_triangle(pt, a0 + tt * (a1 - a0), b0 + tt * (b1 - b0), c0 + tt * (c1 - c0))
        q0 = w[0] * a0 + w[1] * b0 + w[2] * c0
        q1 = w[0] * a1 + w[1] * b1 + w[2] * c1
        sep = wp.dot(p1 - q1, n1)
        push = hh - sep
        if push > 0.0:
            d_rel = (p1 - p0) - (q1 - q0)
            mu = wp.max(friction[i], col_friction[f_best])
            p1 = p1 + push * n1 + friction_delta(d_rel, n1, push + adhesion_push[i], mu)
            support[i] = support_scale
        wp.atomic_add(hits, 0, 1)
    # --- proximity (and inside) at the end positions
    qr = wp.mesh_query_point(col_mesh, p1, 1.0e6)
    if qr.result:
        ia = col_tri[3 * qr.face]
        ib = col_tri[3 * qr.face + 1]
        ic = col_tri[3 * qr.face + 2]
        # wp.Mesh barycentrics: point = u * v0 + v * v1 + (1 - u - v) * v2
        bu = qr.u
        bv = qr.v
        bw = 1.0 - bu - bv
        q1 = bu * col_x1[ia] + bv * col_x1[ib] + bw * col_x1[ic]
        q0 = bu * col_x0[ia] + bv * col_x0[ib] + bw * col_x0[ic]
        hh = h + col_thickness[qr.face]
        d = p1 - q1
        dist = wp.length(d)
        n = wp.vec3(0.0)
        if qr.sign < 0.0:
            wp.atomic_add(hits, 0, inside_only)
            # inside: push out through the closest point
            if dist > 1.0e-12:
                n = -d / dist
            else:
                n = wp.normalize(wp.cross(col_x1[ib] - col_x1[ia], col_x1[ic] - col_x1[ia]))
            dist = -dist
        elif dist < hh:
            if dist > 1.0e-12:
                n = d / dist
            else:
                n = wp.normalize(wp.cross(col_x1[ib] - col_x1[ia], col_x1[ic] - col_x1[ia]))
        if dist < hh:
            push = hh - dist
            d_rel = (p1 - p0) - (q1 - q0)
            mu = wp.max(friction[i], col_friction[qr.face])
            p1 = p1 + push * n + friction_delta(d_rel, n, push + adhesion_push[i], mu)
            support[i] = support_scale
    pa = x1[i]
    if wp.length(p1 - pa) > tol * h:
        changed[0] = 1
    if incremental != 0:
        if p1[0] != pa[0] or p1[1] != pa[1] or p1[2] != pa[2]:
            col_moved[i] = 1
            dn = 1
        else:
            col_moved[i] = 0
        dirty[i] = dn
    x1[i] = p1


@wp.func
def inv_m(i: int, scale: wp.array(dtype=float), ms: wp.array(dtype=float), ml: wp.array(dtype=float)):
    return scale[i] / wp.max(ms[i] + ml[i], 1.0e-12)


@wp.func
def inv_m_supported(i: int, scale: wp.array(dtype=float), ms: wp.array(dtype=float), ml: wp.array(dtype=float),
                    support: wp.array(dtype=float)):
    """Inverse mass of node i in a cloth-cloth response: x SUPPORT_SCALE while it rests on a collider."""
    return support[i] * scale[i] / wp.max(ms[i] + ml[i], 1.0e-12)


@wp.func
def collider_edge_contact(
    e: int,
    x0: wp.array(dtype=wp.vec3),
    x1: wp.array(dtype=wp.vec3),
    edges: wp.array(dtype=wp.vec2i),
    inv_mass_scale: wp.array(dtype=float),
    m_solid: wp.array(dtype=float),
    m_liquid: wp.array(dtype=float),
    thickness: wp.array(dtype=float),
    friction: wp.array(dtype=float),
    col_x0: wp.array(dtype=wp.vec3),
    col_x1: wp.array(dtype=wp.vec3),
    col_edges: wp.array(dtype=wp.vec2i),
    col_edge_thickness: wp.array(dtype=float),
    col_edge_friction: wp.array(dtype=float),
    col_edge_bvh: wp.uint64,
    adhesion_push: wp.array(dtype=float),
    tol: float,
    cull: float,
    marking: int,
    flag: wp.array(dtype=wp.int32),
    dx: wp.array(dtype=wp.vec3),
    cnt: wp.array(dtype=float),
    hits: wp.array(dtype=wp.int32),
    changed: wp.array(dtype=wp.int32),
):
    """Cloth edge e = (a, b) vs moving collider edges (kinematic): the earliest continuous
    edge-edge hit in [0, 1] (coplanarity cubic, Bridson 2002 sec. 6.4), else proximity at x1
    within thickness + collider thickness (sec. 7.2); the correction c n + friction (Coulomb on
    the relative tangential displacement, as collide_colliders) moves the closest point of the
    cloth edge, spread over a and b by weight and inverse mass, into dx / cnt (Jacobi, applied
    by the next collider pass)."""
    ia = edges[e][0]
    ib = edges[e][1]
    wa = inv_m(ia, inv_mass_scale, m_solid, m_liquid)
    wb = inv_m(ib, inv_mass_scale, m_solid, m_liquid)
    if wa == 0.0 and wb == 0.0:
        return
    p0 = x0[ia]
    p1 = x1[ia]
    q0 = x0[ib]
    q1 = x1[ib]
    h = wp.max(thickness[ia], thickness[ib])
    lo = wp.min(wp.min(p0, p1), wp.min(q0, q1)) - wp.vec3(h)
    hi = wp.max(wp.max(p0, p1), wp.max(q0, q1)) + wp.vec3(h)
    query = wp.bvh_query_aabb(col_edge_bvh, lo, hi)
    f = int(0)
    t_best = float(2.0)
    f_best = int(-1)
    # --- continuous test: earliest hit against the swept collider edges
    while wp.bvh_query_next(query, f):
        hh = h + col_edge_thickness[f]
        ic = col_edges[f][0]
        idd = col_edges[f][1]
        r0 = col_x0[ic]
        r1 = col_x1[ic]
        s0 = col_x0[idd]
        s1 = col_x1[idd]
        eta = CCD_ETA * hh
        uv0 = closest_segments(p0, q0, r0, s0)
        d00 = (p0 + uv0[0] * (q0 - p0)) - (r0 + uv0[1] * (s0 - r0))
        if wp.length(d00) - max_disp_rel(p1 - p0, q1 - q0, r1 - r0, s1 - s0) > cull * eta:
            continue  # the cull: ee_ccd would find no hit
        t = ee_ccd(p0, p1, q0, q1, r0, r1, s0, s1, eta)
        if t >= 0.0 and t < t_best:
            t_best = t
            f_best = f
    u = float(0.0)
    v = float(0.0)
    n = wp.vec3(0.0)
    fc = int(-1)
    if f_best >= 0:
        fc = f_best
        ic = col_edges[fc][0]
        idd = col_edges[fc][1]
        r0 = col_x0[ic]
        r1 = col_x1[ic]
        s0 = col_x0[idd]
        s1 = col_x1[idd]
        tt = t_best
        pt = p0 + tt * (p1 - p0)
        qt = q0 + tt * (q1 - q0)
        rt = r0 + tt * (r1 - r0)
        st_ = s0 + tt * (s1 - s0)
        uv = closest_segments(pt, qt, rt, st_)
        u = uv[0]
        v = uv[1]
        n = wp.cross(qt - pt, st_ - rt)
        d0 = (p0 + u * (q0 - p0)) - (r0 + v * (s0 - r0))
        if wp.length(n) < 1.0e-20:
            n = d0  # parallel edges: the direction between the closest points at the start
        if wp.length(n) < 1.0e-20:
            fc = -1
        else:
            n = wp.normalize(n)
            if wp.dot(d0, n) < 0.0:  # from the collider edge towards the cloth edge, at the start
                n = -n
            wp.atomic_add(hits, 0, 1)
    else:
        # --- proximity at the end positions: the nearest collider edge within the thickness
        query2 = wp.bvh_query_aabb(col_edge_bvh, wp.min(p1, q1) - wp.vec3(h), wp.max(p1, q1) + wp.vec3(h))
        g = int(0)
        best = float(1.0e30)
        while wp.bvh_query_next(query2, g):
            hh = h + col_edge_thickness[g]
            ic = col_edges[g][0]
            idd = col_edges[g][1]
            r1 = col_x1[ic]
            s1 = col_x1[idd]
            uv = closest_segments(p1, q1, r1, s1)
            d = (p1 + uv[0] * (q1 - p1)) - (r1 + uv[1] * (s1 - r1))
            dist = wp.length(d)
            if dist < hh and dist - hh < best and dist > 1.0e-12:
                best = dist - hh
                fc = g
                u = uv[0]
                v = uv[1]
                n = d / dist
        if fc >= 0:
            ic = col_edges[fc][0]
            idd = col_edges[fc][1]
            d0 = (p0 + u * (q0 - p0)) - (col_x0[ic] + v * (col_x0[idd] - col_x0[ic]))
            if wp.dot(d0, n) < 0.0:  # keep the side of the start of the substep
                n = -n
    if fc < 0:
        return
    ic = col_edges[fc][0]
    idd = col_edges[fc][1]
    hh = h + col_edge_thickness[fc]
    e1 = p1 + u * (q1 - p1)
    f1 = col_x1[ic] + v * (col_x1[idd] - col_x1[ic])
    sep = wp.dot(e1 - f1, n)
    c = hh - sep
    if c <= 0.0:
        return
    ca = 1.0 - u
    cb = u
    den = ca * ca * wa + cb * cb * wb
    if den <= 0.0:
        return
    e0 = p0 + u * (q0 - p0)
    f0 = col_x0[ic] + v * (col_x0[idd] - col_x0[ic])
    d_rel = (e1 - e0) - (f1 - f0)
    mu = wp.max(wp.max(friction[ia], friction[ib]), col_edge_friction[fc])
    push_adh = ca * adhesion_push[ia] + cb * adhesion_push[ib]
    corr = c * n + friction_delta(d_rel, n, c + push_adh, mu)
    imp = corr / den
    if c > tol * h:
        changed[0] = 1
    if marking != 0:
        flag[ia] = 1
        flag[ib] = 1
    if wa > 0.0:
        wp.atomic_add(dx, ia, imp * (ca * wa))
        wp.atomic_add(cnt, ia, 1.0)
    if wb > 0.0:
        wp.atomic_add(dx, ib, imp * (cb * wb))
        wp.atomic_add(cnt, ib, 1.0)


@wp.func
def boxes_overlap(lo: wp.vec3, hi: wp.vec3, b_lo: wp.vec3, b_hi: wp.vec3):
    """The BVH's own overlap test of two boxes (closed: touching boxes overlap)."""
    return not (lo[0] > b_hi[0] or lo[1] > b_hi[1] or lo[2] > b_hi[2] or hi[0] < b_lo[0] or hi[1] < b_lo[1]
                or hi[2] < b_lo[2])


@wp.func
def vertex_pair(
    i: int,
    f: int,
    ia: int,
    ib: int,
    ic: int,
    p0: wp.vec3,
    p1: wp.vec3,
    h: float,
    wi: float,
    x0: wp.array(dtype=wp.vec3),
    x1: wp.array(dtype=wp.vec3),
    inv_mass_scale: wp.array(dtype=float),
    m_solid: wp.array(dtype=float),
    m_liquid: wp.array(dtype=float),
    friction: wp.array(dtype=float),
    ccd: int,
    respond: int,
    adhesion_push: wp.array(dtype=float),
    tol: float,
    cull: float,
    support: wp.array(dtype=float),
    only_dirty: int,
    dirty: wp.array(dtype=wp.int32),
    marking: int,
    dx: wp.array(dtype=wp.vec3),
    cnt: wp.array(dtype=float),
    flag: wp.array(dtype=wp.int32),
    hits: wp.array(dtype=wp.int32),
    changed: wp.array(dtype=wp.int32),
):
    """Cloth vertex i (start p0, end p1, thickness h, inverse mass wi) vs cloth triangle f =
    (ia, ib, ic), no shared node: the tests and the response of self_vertex_contact."""
    if only_dirty != 0:
        if dirty[ia] == 0 and dirty[ib] == 0 and dirty[ic] == 0:
            return
    a0 = x0[ia]
    b0 = x0[ib]
    c0 = x0[ic]
    a1 = x1[ia]
    b1 = x1[ib]
    c1 = x1[ic]
    # side of the pair at the start of the substep (and its distance, for the cull)
    w0 = closest_point_triangle(p0, a0, b0, c0)
    q0 = w0[0] * a0 + w0[1] * b0 + w0[2] * c0
    hit = float(-1.0)
    if ccd != 0:
        eta = CCD_ETA * h
        reach = max_disp_rel(a1 - a0, p1 - p0, b1 - b0, c1 - c0)
        if wp.length(p0 - q0) - reach <= cull * eta:
            hit = vf_ccd(p0, p1, a0, a1, b0, b1, c0, c1, eta)
    if marking != 0 and hit >= 0.0:
        flag[i] = 1
        flag[ia] = 1
        flag[ib] = 1
        flag[ic] = 1
    if respond == 0:
        if hit >= 0.0:
            flag[i] = 1
            flag[ia] = 1
            flag[ib] = 1
            flag[ic] = 1
            wp.atomic_add(hits, 0, 1)
        return
    n0 = wp.cross(b0 - a0, c0 - a0)
    ln0 = wp.length(n0)
    if ln0 < 1.0e-20:
        return
    n0 = n0 / ln0
    side = wp.sign(wp.dot(p0 - q0, n0))
    if side == 0.0:
        side = 1.0
    w = wp.vec3(0.0)
    n = wp.vec3(0.0)
    target = float(0.0)
    if hit >= 0.0:
        pt = p0 + hit * (p1 - p0)
        at = a0 + hit * (a1 - a0)
        bt = b0 + hit * (b1 - b0)
        ct = c0 + hit * (c1 - c0)
        w = closest_point_triangle(pt, at, bt, ct)
        n = wp.normalize(wp.cross(bt - at, ct - at)) * side
        target = CCD_TARGET * h
        wp.atomic_add(hits, 0, 1)
    else:
        # proximity at the end positions, only for a pair that stays on its side
        w = closest_point_triangle(p1, a1, b1, c1)
        q1 = w[0] * a1 + w[1] * b1 + w[2] * c1
        d = p1 - q1
        dist = wp.length(d)
        if dist >= h or dist < 1.0e-12:
            return
        n = d / dist
        n1 = wp.cross(b1 - a1, c1 - a1)
        if wp.dot(n1, n0) <= 0.0 or wp.dot(n, n0) * side <= 0.0:
            return
        target = h
    q1 = w[0] * a1 + w[1] * b1 + w[2] * c1
    sep = wp.dot(p1 - q1, n)
    c = target - sep
    if c <= 0.0:
        return
    wa = inv_m_supported(ia, inv_mass_scale, m_solid, m_liquid, support)
    wb = inv_m_supported(ib, inv_mass_scale, m_solid, m_liquid, support)
    wc = inv_m_supported(ic, inv_mass_scale, m_solid, m_liquid, support)
    den = wi + w[0] * w[0] * wa + w[1] * w[1] * wb + w[2] * w[2] * wc
    if den <= 0.0:
        return
    q0b = w[0] * a0 + w[1] * b0 + w[2] * c0
    d_rel = (p1 - p0) - (q1 - q0b)
    corr = c * n + friction_delta(d_rel, n, c + adhesion_push[i], friction[i])
    imp = corr / den
    if c > tol * h:
        changed[0] = 1
    if marking != 0:
        flag[i] = 1
        flag[ia] = 1
        flag[ib] = 1
        flag[ic] = 1
    wp.atomic_add(dx, i, imp * wi)
    wp.atomic_add(cnt, i, 1.0)
    wp.atomic_sub(dx, ia, imp * (w[0] * wa))
    wp.atomic_sub(dx, ib, imp * (w[1] * wb))
    wp.atomic_sub(dx, ic, imp * (w[2] * wc))
    wp.atomic_add(cnt, ia, 1.0)
    wp.atomic_add(cnt, ib, 1.0)
    wp.atomic_add(cnt, ic, 1.0)


@wp.func
def self_vertex_contact(
    i: int,
    x0: wp.array(dtype=wp.vec3),
    x1: wp.array(dtype=wp.vec3),
    tri: wp.array(dtype=wp.int32),
    inv_mass_scale: wp.array(dtype=float),
    m_solid: wp.array(dtype=float),
    m_liquid: wp.array(dtype=float),
    thickness: wp.array(dtype=float),
    friction: wp.array(dtype=float),
    tri_bvh: wp.uint64,
    ccd: int,
    respond: int,
    adhesion_push: wp.array(dtype=float),
    tol: float,
    cull: float,
    support: wp.array(dtype=float),
    only_dirty: int,
    dirty: wp.array(dtype=wp.int32),
    marking: int,
    lists: int,
    build: int,
    cap: int,
    grow: float,
    tri_lower: wp.array(dtype=wp.vec3),
    tri_upper: wp.array(dtype=wp.vec3),
    vt_list: wp.array(dtype=wp.int32),
    vt_count: wp.array(dtype=wp.int32),
    x0_ref: wp.array(dtype=wp.vec3),
    x_ref: wp.array(dtype=wp.vec3),
    overflow: wp.array(dtype=wp.int32),
    dx: wp.array(dtype=wp.vec3),
    cnt: wp.array(dtype=float),
    flag: wp.array(dtype=wp.int32),
    hits: wp.array(dtype=wp.int32),
    changed: wp.array(dtype=wp.int32),
):
    """Cloth vertex i vs cloth triangles: proximity repulsion at x1 and continuous test x0 -> x1.

    respond = 1: accumulate corrections into dx / cnt; respond = 0: only flag the nodes of
    every pair still colliding continuously (fail-safe detection). only_dirty = 1 (vertex i
    clean, `tri_bvh` then the dirty-triangle BVH): only triangles with a dirty node (BridsonCollisions.dirty).
    marking = 1 (a collision iteration with incremental passes): the four nodes of a pair with a
    continuous hit or a correction get flag = 1, for the next pass's dirty flags.
    lists = 1 (CollisionParams.candidate_lists): build = 1, the query box grown by `grow` is
    walked in `tri_bvh` and its candidates are kept in vt_list[i cap ...] (x0_ref[i], x_ref[i] = p0, p1;
    overflow[0] = 1 past `cap`); build = 0, the kept candidates are read instead of walking
    the BVH. Either way only the candidates whose box (tri_lower / tri_upper) overlaps the
    query box are tested: the very set, in the very order, of the BVH walk without lists."""
    p0 = x0[i]
    p1 = x1[i]
    h = thickness[i]
    # reach of the query: the sweep grown by h (the proximity test at x1 needs h). The tighter
    # box of the continuous test alone (reach_ccd, as the edge tests use) would be exact too,
    # but every form of it tried took this kernel from 126 to 135-146 registers per thread,
    # past the 128 that let two 256-thread blocks share an SM (sm_90 cubin, seventh session)
    lo = wp.min(p0, p1) - wp.vec3(h)
    hi = wp.max(p0, p1) + wp.vec3(h)
    read = int(0)  # 1: the candidates come from the list kept at its last build
    qlo = lo
    qhi = hi
    if lists != 0:
        if build != 0:
            qlo = lo - wp.vec3(grow)
            qhi = hi + wp.vec3(grow)
        else:
            read = 1
            qlo = wp.vec3(1.0e30)  # (an empty box: the walk is not used)
            qhi = wp.vec3(-1.0e30)
    query = wp.bvh_query_aabb(tri_bvh, qlo, qhi)
    f = int(0)
    base = i * cap
    n_kept = int(0)
    if read != 0:
        n_kept = vt_count[i]
    wi = inv_m_supported(i, inv_mass_scale, m_solid, m_liquid, support)
    j = int(0)
    if read != 0:
        for jj in range(n_kept):
            f = vt_list[base + jj]
            if not boxes_overlap(lo, hi, tri_lower[f], tri_upper[f]):
                continue
            vertex_pair(i, f, tri[3 * f], tri[3 * f + 1], tri[3 * f + 2], p0, p1, h, wi, x0, x1, inv_mass_scale,
                        m_solid, m_liquid, friction, ccd, respond, adhesion_push, tol, cull, support, only_dirty,
                        dirty, marking, dx, cnt, flag, hits, changed)
    else:
        while wp.bvh_query_next(query, f):
            ia = tri[3 * f]
            ib = tri[3 * f + 1]
            ic = tri[3 * f + 2]
            if ia == i or ib == i or ic == i:
                continue
            if lists != 0:  # (a build: keep every candidate of the grown box)
                if j < cap:
                    vt_list[base + j] = f
                j += 1
                if not boxes_overlap(lo, hi, tri_lower[f], tri_upper[f]):
                    continue
            vertex_pair(i, f, ia, ib, ic, p0, p1, h, wi, x0, x1, inv_mass_scale, m_solid, m_liquid, friction, ccd,
                        respond, adhesion_push, tol, cull, support, only_dirty, dirty, marking, dx, cnt, flag, hits,
                        changed)
    if lists != 0 and build != 0:
        vt_count[i] = wp.min(j, cap)
        x0_ref[i] = p0
        x_ref[i] = p1
        if j > cap:
            overflow[0] = 1


@wp.func
def self_edge_pair(
    e: int,
    f: int,
    x0: wp.array(dtype=wp.vec3),
    x1: wp.array(dtype=wp.vec3),
    edges: wp.array(dtype=wp.vec2i),
    inv_mass_scale: wp.array(dtype=float),
    m_solid: wp.array(dtype=float),
    m_liquid: wp.array(dtype=float),
    friction: wp.array(dtype=float),
    h: float,
    respond: int,
    tol: float,
    cull: float,
    support: wp.array(dtype=float),
    marking: int,
    dx: wp.array(dtype=wp.vec3),
    cnt: wp.array(dtype=float),
    flag: wp.array(dtype=wp.int32),
    hits: wp.array(dtype=wp.int32),
    changed: wp.array(dtype=wp.int32),
):
    """Continuous test of cloth edges e and f (f > e) and its response (self_edge_contact);
    marking = 1: a hit flags the four nodes (for the next pass's dirty flags)."""
    ia = edges[e][0]
    ib = edges[e][1]
    ic = edges[f][0]
    idd = edges[f][1]
    if ic == ia or ic == ib or idd == ia or idd == ib:
        return
    p0 = x0[ia]
    p1 = x1[ia]
    q0 = x0[ib]
    q1 = x1[ib]
    r0 = x0[ic]
    r1 = x1[ic]
    s0 = x0[idd]
    s1 = x1[idd]
    eta = CCD_ETA * h
    uv0 = closest_segments(p0, q0, r0, s0)
    d00 = (p0 + uv0[0] * (q0 - p0)) - (r0 + uv0[1] * (s0 - r0))
    if wp.length(d00) - max_disp_rel(p1 - p0, q1 - q0, r1 - r0, s1 - s0) > cull * eta:
        return  # the cull: ee_ccd would find no hit
    t = ee_ccd(p0, p1, q0, q1, r0, r1, s0, s1, eta)
    if t < 0.0:
        return
    wp.atomic_add(hits, 0, 1)
    if marking != 0:
        flag[ia] = 1
        flag[ib] = 1
        flag[ic] = 1
        flag[idd] = 1
    if respond == 0:
        flag[ia] = 1
        flag[ib] = 1
        flag[ic] = 1
        flag[idd] = 1
        return
    pt = p0 + t * (p1 - p0)
    qt = q0 + t * (q1 - q0)
    rt = r0 + t * (r1 - r0)
    st_ = s0 + t * (s1 - s0)
    ab = closest_segments(pt, qt, rt, st_)
    u = ab[0]
    v = ab[1]
    n = wp.cross(qt - pt, st_ - rt)
    ln = wp.length(n)
    if ln < 1.0e-20:
        # parallel edges: use the direction between the closest points at the start
        n = (p0 + u * (q0 - p0)) - (r0 + v * (s0 - r0))
        ln = wp.length(n)
        if ln < 1.0e-20:
            return
    n = n / ln
    # orient n from edge f towards edge e using the start configuration
    d0 = (p0 + u * (q0 - p0)) - (r0 + v * (s0 - r0))
    if wp.dot(d0, n) < 0.0:
        n = -n
    e1 = p1 + u * (q1 - p1)
    f1 = r1 + v * (s1 - r1)
    sep = wp.dot(e1 - f1, n)
    c = CCD_TARGET * h - sep
    if c <= 0.0:
        return
    wa = inv_m_supported(ia, inv_mass_scale, m_solid, m_liquid, support)
    wb = inv_m_supported(ib, inv_mass_scale, m_solid, m_liquid, support)
    wc = inv_m_supported(ic, inv_mass_scale, m_solid, m_liquid, support)
    wd = inv_m_supported(idd, inv_mass_scale, m_solid, m_liquid, support)
    ca = 1.0 - u
    cb = u
    cc = 1.0 - v
    cd = v
    den = ca * ca * wa + cb * cb * wb + cc * cc * wc + cd * cd * wd
    if den <= 0.0:
        return
    e0 = p0 + u * (q0 - p0)
    f0 = r0 + v * (s0 - r0)
    d_rel = (e1 - e0) - (f1 - f0)
    corr = c * n + friction_delta(d_rel, n, c, friction[ia])
    imp = corr / den
    if c > tol * h:
        changed[0] = 1
    wp.atomic_add(dx, ia, imp * (ca * wa))
    wp.atomic_add(dx, ib, imp * (cb * wb))
    wp.atomic_sub(dx, ic, imp * (cc * wc))
    wp.atomic_sub(dx, idd, imp * (cd * wd))
    wp.atomic_add(cnt, ia, 1.0)
    wp.atomic_add(cnt, ib, 1.0)
    wp.atomic_add(cnt, ic, 1.0)
    wp.atomic_add(cnt, idd, 1.0)


@wp.func
def self_edge_contact(
    e: int,
    x0: wp.array(dtype=wp.vec3),
    x1: wp.array(dtype=wp.vec3),
    edges: wp.array(dtype=wp.vec2i),
    tri_edges: wp.array(dtype=wp.vec3i),
    inv_mass_scale: wp.array(dtype=float),
    m_solid: wp.array(dtype=float),
    m_liquid: wp.array(dtype=float),
    thickness: wp.array(dtype=float),
    friction: wp.array(dtype=float),
    tri_bvh: wp.uint64,
    respond: int,
    tol: float,
    cull: float,
    support: wp.array(dtype=float),
    only_dirty: int,
    dirty: wp.array(dtype=wp.int32),
    marking: int,
    lists: int,
    build: int,
    cap: int,
    grow: float,
    static_eps: float,
    tri_lower: wp.array(dtype=wp.vec3),
    tri_upper: wp.array(dtype=wp.vec3),
    ee_list: wp.array(dtype=wp.int32),
    ee_count: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
    early: int,
    tri: wp.array(dtype=wp.int32),
    static_hits: wp.array(dtype=wp.int32),
    dx: wp.array(dtype=wp.vec3),
    cnt: wp.array(dtype=float),
    flag: wp.array(dtype=wp.int32),
    hits: wp.array(dtype=wp.int32),
    changed: wp.array(dtype=wp.int32),
):
    """Continuous edge-edge test of cloth edge e against cloth edges f > e (no shared node);
    only_dirty = 1 (edge e clean, `tri_bvh` then the dirty-triangle BVH, which holds the
    owner of every dirty edge): only edges f with a dirty node.

    The candidates come from the swept triangle BVH (the box of a triangle holds the boxes of
    its edges): every edge f is owned by one of its triangles (tri_edges, -1 elsewhere), so
    each pair is tested once, and no BVH of its own is refit per pass.
    lists = 1 (CollisionParams.candidate_lists): as in self_vertex_contact, with the triangles
    of a box that also holds the fail-safe's static query (static_eps around the edge at x1),
    so that static_edge_check reads the same list (ee_list[e cap ...]). Returns 1 when that
    list holds every candidate of this pass (lists on, no overflow), else 0.

    early = 1 (a collision iteration with CollisionParams.static_test_in_iterations): the same
    walk also runs the fail-safe's static test (static_pair) on every triangle it tests
    that overlaps the static query box (static_eps around edge e at x1, inside the walk's box:
    static_eps <= reach_ccd), for the pairs with a dirty node when only_dirty = 1; a hit flags
    its five nodes, so they are dirty in the next pass, and counts in static_hits[0]."""
    ia = edges[e][0]
    ib = edges[e][1]
    p0 = x0[ia]
    p1 = x1[ia]
    q0 = x0[ib]
    q1 = x1[ib]
    h = wp.max(thickness[ia], thickness[ib])
    g = reach_ccd(h, cull)  # (edge-edge pairs have no proximity test)
    lo = wp.min(wp.min(p0, p1), wp.min(q0, q1)) - wp.vec3(g)
    hi = wp.max(wp.max(p0, p1), wp.max(q0, q1)) + wp.vec3(g)
    slo = wp.min(p1, q1) - wp.vec3(static_eps)  # the static test's query box (static_edge_check)
    shi = wp.max(p1, q1) + wp.vec3(static_eps)
    read = int(0)
    qlo = lo
    qhi = hi
    if lists != 0:
        if build != 0:
            gb = wp.max(g, static_eps) + grow
            qlo = wp.min(wp.min(p0, p1), wp.min(q0, q1)) - wp.vec3(gb)
            qhi = wp.max(wp.max(p0, p1), wp.max(q0, q1)) + wp.vec3(gb)
        else:
            read = 1
            qlo = wp.vec3(1.0e30)
            qhi = wp.vec3(-1.0e30)
    query = wp.bvh_query_aabb(tri_bvh, qlo, qhi)
    t = int(0)
    base = e * cap
    n = int(0)
    if read != 0:
        n = ee_count[e]
    j = int(0)
    while j >= 0:
        if read != 0:
            if j >= n:
                break
            t = ee_list[base + j]
            j += 1
        elif not wp.bvh_query_next(query, t):
            break
        if lists != 0:
            if build != 0:
                if j < cap:
                    ee_list[base + j] = t
                j += 1
            if not boxes_overlap(lo, hi, tri_lower[t], tri_upper[t]):
                continue
        if early != 0:
            if boxes_overlap(slo, shi, tri_lower[t], tri_upper[t]):
                static_pair(ia, ib, t, tri, x0, x1, static_eps, only_dirty, dirty, flag, static_hits)
        own = tri_edges[t]
        for k in range(3):
            f = own[k]
            if f > e:
                if only_dirty != 0:
                    if dirty[edges[f][0]] == 0 and dirty[edges[f][1]] == 0:
                        continue
                self_edge_pair(e, f, x0, x1, edges, inv_mass_scale, m_solid, m_liquid, friction, h, respond, tol, cull,
                               support, marking, dx, cnt, flag, hits, changed)
    complete = int(0)  # 1: ee_list holds every candidate of this pass
    if lists != 0:
        complete = 1
        if build != 0:
            ee_count[e] = wp.min(j, cap)
            if j > cap:
                overflow[0] = 1
                complete = 0
    return complete


@wp.func
def edge_triangle_near(p: wp.vec3, q: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3, eps: float):
    """True when segment pq crosses triangle abc or passes within eps of crossing it (both
    ends within eps of the plane or on opposite sides, at a point within eps of the triangle)."""
    n = wp.cross(b - a, c - a)
    ln = wp.length(n)
    if ln < 1.0e-20:
        return False
    n = n / ln
    dp = wp.dot(p - a, n)
    dq = wp.dot(q - a, n)
    if (dp > eps and dq > eps) or (dp < -eps and dq < -eps):
        return False
    r = p
    if dp * dq < 0.0:
        r = p + (dp / (dp - dq)) * (q - p)
    elif wp.abs(dq) < wp.abs(dp):
        r = q
    w = closest_point_triangle(r, a, b, c)
    if wp.length(r - (w[0] * a + w[1] * b + w[2] * c)) <= eps:
        return True
    if wp.abs(dp) <= eps and wp.abs(dq) <= eps:
        # segment lying in the plane: test its other end too
        r2 = q
        if wp.abs(dq) < wp.abs(dp):
            r2 = p
        w2 = closest_point_triangle(r2, a, b, c)
        return wp.length(r2 - (w2[0] * a + w2[1] * b + w2[2] * c)) <= eps
    return False


@wp.func
def static_pair(ia: int, ib: int, f: int, tri: wp.array(dtype=wp.int32), x0: wp.array(dtype=wp.vec3),
                x1: wp.array(dtype=wp.vec3), eps: float, only_dirty: int, dirty: wp.array(dtype=wp.int32),
                flag: wp.array(dtype=wp.int32), hits: wp.array(dtype=wp.int32)):
    """The fail-safe's static test of edge ia-ib against candidate triangle f (skipped when they
    share a node, and with only_dirty = 1 when no node of f is dirty): a pair that crosses or
    nearly crosses (within eps) at the end positions x1 but did not at the start positions x0
    (both [m]) flags its five nodes and counts in hits[0]. One function for its two callers
    (static_edge_check, and the collision iterations' edge walk with
    CollisionParams.static_test_in_iterations), so both evaluate the same arithmetic."""
    a = tri[3 * f]
    b = tri[3 * f + 1]
    c = tri[3 * f + 2]
    if a == ia or a == ib or b == ia or b == ib or c == ia or c == ib:
        return
    if only_dirty != 0:
        if dirty[a] == 0 and dirty[b] == 0 and dirty[c] == 0:
            return
    if not edge_triangle_near(x1[ia], x1[ib], x1[a], x1[b], x1[c], eps):
        return
    if edge_triangle_near(x0[ia], x0[ib], x0[a], x0[b], x0[c], eps):
        return
    flag[ia] = 1
    flag[ib] = 1
    flag[a] = 1
    flag[b] = 1
    flag[c] = 1
    wp.atomic_add(hits, 0, 1)


@wp.func
def static_edge_check(
    e: int,
    x0: wp.array(dtype=wp.vec3),
    x1: wp.array(dtype=wp.vec3),
    edges: wp.array(dtype=wp.vec2i),
    tri: wp.array(dtype=wp.int32),
    tri_bvh: wp.uint64,
    eps: float,
    only_dirty: int,
    dirty: wp.array(dtype=wp.int32),
    read: int,
    cap: int,
    tri_lower: wp.array(dtype=wp.vec3),
    tri_upper: wp.array(dtype=wp.vec3),
    ee_list: wp.array(dtype=wp.int32),
    ee_count: wp.array(dtype=wp.int32),
    flag: wp.array(dtype=wp.int32),
    hits: wp.array(dtype=wp.int32),
):
    """Fail-safe detection at the end positions: edge-triangle pairs (no shared node) that
    cross or nearly cross (within eps) at x1 but did not at x0 flag their five nodes;
    only_dirty = 1 (edge e clean, `tri_bvh` the dirty-triangle BVH): only triangles with a
    dirty node. read = 1 (CollisionParams.candidate_lists): the candidates are edge e's list
    of this pass (self_edge_contact), those whose box overlaps the query box."""
    ia = edges[e][0]
    ib = edges[e][1]
    p1 = x1[ia]
    q1 = x1[ib]
    lo = wp.min(p1, q1) - wp.vec3(eps)
    hi = wp.max(p1, q1) + wp.vec3(eps)
    qlo = lo
    qhi = hi
    n = int(0)
    if read != 0:
        n = ee_count[e]
        qlo = wp.vec3(1.0e30)
        qhi = wp.vec3(-1.0e30)
    query = wp.bvh_query_aabb(tri_bvh, qlo, qhi)
    f = int(0)
    j = int(0)
    while j >= 0:
        if read != 0:
            if j >= n:
                break
            f = ee_list[e * cap + j]
            j += 1
            if not boxes_overlap(lo, hi, tri_lower[f], tri_upper[f]):
                continue
        elif not wp.bvh_query_next(query, f):
            break
        static_pair(ia, ib, f, tri, x0, x1, eps, only_dirty, dirty, flag, hits)


def _contacts_kernel(EDGES: int, LISTS: int):
    """The contact tests of one pass, one kernel per kind (both take the same arguments, one
    list of them in BridsonCollisions._contacts), with two compile-time constants:

    * EDGES = 0, `vertex_contacts`: thread k = cloth vertex k vs cloth triangles (self_vt;
      respond = 0: continuous only, the fail-safe's detection). EDGES = 1, `edge_contacts`:
      thread e = cloth edge e; col_ee, vs collider edges; self_ee, vs cloth edges; respond = 0
      with self_vt, the fail-safe's static edge-triangle test (tolerance static_eps). The two
      are independent (they share no write but the atomic sums) and separate kernels: fused
      (before issue 7's split) the launch needed the registers of the largest path, 255 per
      thread with spills, which left the GPU one warp in eight to hide the BVH walks' memory
      latency.
    * LISTS: the candidate lists (CollisionParams.candidate_lists) compiled in or out, so the
      kernels without them keep their registers (vertex 124 against 154, edge 165 against 188
      per thread as a runtime flag, sm_90).

    They write only dx / cnt / flags, the lists and the atomic sums; nothing when
    active[0] == 0."""

    def contacts(
        x0: wp.array(dtype=wp.vec3),
        x1: wp.array(dtype=wp.vec3),
        node_count: int,
        tri: wp.array(dtype=wp.int32),
        edges: wp.array(dtype=wp.vec2i),
        tri_edges: wp.array(dtype=wp.vec3i),
        inv_mass_scale: wp.array(dtype=float),
        m_solid: wp.array(dtype=float),
        m_liquid: wp.array(dtype=float),
        thickness: wp.array(dtype=float),
        friction: wp.array(dtype=float),
        adhesion_push: wp.array(dtype=float),
        tri_bvh: wp.uint64,
        self_vt: int,
        ccd: int,
        respond: int,
        self_ee: int,
        static_eps: float,
        col_ee: int,
        col_x0: wp.array(dtype=wp.vec3),
        col_x1: wp.array(dtype=wp.vec3),
        col_edges: wp.array(dtype=wp.vec2i),
        col_edge_thickness: wp.array(dtype=float),
        col_edge_friction: wp.array(dtype=float),
        col_edge_bvh: wp.uint64,
        tol: float,
        cull: float,
        support: wp.array(dtype=float),
        active: wp.array(dtype=wp.int32),
        incremental: int,
        dirty: wp.array(dtype=wp.int32),
        dirty_bvh: wp.uint64,
        fs_pass: wp.array(dtype=wp.int32),
        later: wp.array(dtype=wp.int32),
        dx: wp.array(dtype=wp.vec3),
        cnt: wp.array(dtype=float),
        flag: wp.array(dtype=wp.int32),
        hits: wp.array(dtype=wp.int32),
        edge_hits: wp.array(dtype=wp.int32),
        changed: wp.array(dtype=wp.int32),
        cap: int,
        grow: float,
        tri_lower: wp.array(dtype=wp.vec3),
        tri_upper: wp.array(dtype=wp.vec3),
        vt_list: wp.array(dtype=wp.int32),
        vt_count: wp.array(dtype=wp.int32),
        ee_list: wp.array(dtype=wp.int32),
        ee_count: wp.array(dtype=wp.int32),
        x0_ref: wp.array(dtype=wp.vec3),
        x_ref: wp.array(dtype=wp.vec3),
        list_need: wp.array(dtype=wp.int32),
        list_overflow: wp.array(dtype=wp.int32),
        early_static: int,
        static_hits: wp.array(dtype=wp.int32),
    ):
        if active[0] == 0:
            return
        if EDGES == 0:
            k = wp.tid()
            bvh = tri_bvh
            only = int(0)
            if incremental != 0:
                if later[0] != 0:  # (the substep's first pass tests everything)
                    if dirty[k] == 0:  # a clean vertex: only the triangles with a dirty node
                        only = 1
                        if LISTS == 0:  # (the lists hold every candidate; a clean vertex filters them)
                            bvh = dirty_bvh
            build = int(0)
            if LISTS != 0:
                build = list_need[0]
            self_vertex_contact(k, x0, x1, tri, inv_mass_scale, m_solid, m_liquid, thickness, friction, bvh, ccd,
                                respond, adhesion_push, tol, cull, support, only, dirty, incremental * respond, LISTS,
                                build, cap, grow, tri_lower, tri_upper, vt_list, vt_count, x0_ref, x_ref, list_overflow,
                                dx, cnt, flag, hits, changed)
        else:
            e = wp.tid()
            clean = int(0)
            if incremental != 0:
                if later[0] != 0:  # (the substep's first pass tests everything)
                    if dirty[edges[e][0]] == 0 and dirty[edges[e][1]] == 0:
                        clean = 1
            mk = incremental * respond
            if col_ee != 0 and clean == 0:  # (a clean edge: the same input as its last test, which corrected nothing)
                collider_edge_contact(e, x0, x1, edges, inv_mass_scale, m_solid, m_liquid, thickness, friction,
                                      col_x0, col_x1, col_edges, col_edge_thickness, col_edge_friction, col_edge_bvh,
                                      adhesion_push, tol, cull, mk, flag, dx, cnt, edge_hits, changed)
            build = int(0)
            if LISTS != 0:
                build = list_need[0]
            listed = int(0)  # 1: edge e's list holds every candidate of this pass
            # early_static (CollisionParams.static_test_in_iterations, incremental passes): the
            # collision iterations run the fail-safe's static test in their edge walk, so the
            # fail-safe's first pass tests only the pairs with a dirty node, as its later passes do
            early = early_static * mk * self_vt
            if self_ee != 0:
                bvh = tri_bvh
                if clean != 0 and LISTS == 0:
                    bvh = dirty_bvh
                listed = self_edge_contact(e, x0, x1, edges, tri_edges, inv_mass_scale, m_solid, m_liquid, thickness,
                                           friction, bvh, respond, tol, cull, support, clean, dirty, mk, LISTS, build,
                                           cap, grow, static_eps, tri_lower, tri_upper, ee_list, ee_count,
                                           list_overflow, early, tri, static_hits, dx, cnt, flag, hits, changed)
            if respond == 0 and self_vt != 0:
                # without early_static the static test has no earlier run in the substep's first
                # fail-safe pass: all of it there
                sc = int(0)
                bvh2 = tri_bvh
                if clean != 0 and (fs_pass[0] > 0 or early_static != 0):
                    sc = 1
                    if LISTS == 0:
                        bvh2 = dirty_bvh
                static_edge_check(e, x0, x1, edges, tri, bvh2, static_eps, sc, dirty, listed, cap, tri_lower,
                                  tri_upper, ee_list, ee_count, flag, hits)

    name = "edge_contacts" if EDGES else "vertex_contacts"
    return wp.kernel(contacts, name=(name + "_listed") if LISTS else name)


EDGE_MAX_REGISTERS = 128
"""Register cap of `edge_contacts_capped` (CollisionParams.edge_max_registers) [count]."""
vertex_contacts = _contacts_kernel(0, 0)
vertex_contacts_listed = _contacts_kernel(0, 1)
edge_contacts = _contacts_kernel(1, 0)
edge_contacts_listed = _contacts_kernel(1, 1)
edge_contacts_capped = wp.kernel(edge_contacts.func, name="edge_contacts_capped", cuda_max_registers=EDGE_MAX_REGISTERS)
edge_contacts_listed_capped = wp.kernel(edge_contacts_listed.func, name="edge_contacts_listed_capped",
                                        cuda_max_registers=EDGE_MAX_REGISTERS)
"""`edge_contacts` compiled with at most EDGE_MAX_REGISTERS registers per thread (CUDA
__maxnreg__, spills to local memory): the same code and results, a GPU speed choice (165
registers uncapped: 12 warps per SM in 128-thread blocks; capped, 16). Not with
`enable_cuda_smem_spilling`: ptxas refuses shared-memory spills in a module whose functions
use the ABI (C7800), which Warp's deterministic mode (shot.deterministic) produces, so the
module failed to build for the determinism check on an H100 (seventh session)."""


@wp.kernel
def clear_flag(flag: wp.array(dtype=wp.int32)):
    """flag[0] = 0 (one thread)."""
    flag[0] = 0


@wp.kernel
def apply_corrections(x: wp.array(dtype=wp.vec3), dx: wp.array(dtype=wp.vec3), cnt: wp.array(dtype=float),
                      relax: float, incremental: int, active: wp.array(dtype=wp.int32),
                      flag: wp.array(dtype=wp.int32), dirty: wp.array(dtype=wp.int32)):
    """x += dx min(relax, count) / count (averaged Jacobi corrections, over-relaxed), buffers
    cleared (a scene without colliders). incremental != 0: nothing once the loop has ended
    (active[0] == 0), and the next contact pass's dirty[i] = a correction applied or flag[i]
    (nothing else moves x between the passes); flag cleared."""
    i = wp.tid()
    c = cnt[i]
    if incremental != 0:
        if active[0] == 0:
            return
        d = flag[i]
        if c > 0.0:
            d = 1
        dirty[i] = d
        flag[i] = 0
    if c > 0.0:
        x[i] = x[i] + dx[i] * (wp.min(relax, c) / c)
    dx[i] = wp.vec3(0.0)
    cnt[i] = 0.0


@wp.kernel
def revert_flagged(x0: wp.array(dtype=wp.vec3), x1: wp.array(dtype=wp.vec3), flag: wp.array(dtype=wp.int32),
                   inv_mass_scale: wp.array(dtype=float), active: wp.array(dtype=wp.int32),
                   hits: wp.array(dtype=wp.int32), pass_index: wp.array(dtype=wp.int32), last_pass: int,
                   incremental: int, dirty: wp.array(dtype=wp.int32)):
    """Fail-safe: when this pass found collisions, flagged nodes (every node in pass
    `last_pass`) go back to their start positions. A pass without hits flags no node, and
    neither does one after the loop ended (active[0] == 0), so there is nothing to do.
    incremental != 0: the next pass's dirty[i] = flagged (reverted, or pinned in a colliding
    pair), every node after the last pass; nothing else moved."""
    i = wp.tid()
    if active[0] == 0 or hits[0] == 0:
        return
    if (flag[i] != 0 or pass_index[0] == last_pass) and inv_mass_scale[i] != 0.0:
        x1[i] = x0[i]
    if incremental != 0:
        if flag[i] != 0 or pass_index[0] == last_pass:
            dirty[i] = 1
        else:
            dirty[i] = 0
    flag[i] = 0


@wp.kernel
def arm_failsafe(dirty: wp.array(dtype=wp.int32), active: wp.array(dtype=wp.int32)):
    """With the static test in the collision iterations (early_static): the fail-safe runs
    (active[0] = 1, cleared by the last substep's record_passes) only where some node is dirty
    at its start. With every node clean its first pass could test no pair (each repeats its
    last test, which found nothing: BridsonCollisions.dirty), so it would find nothing and end."""
    i = wp.tid()
    if dirty[i] != 0:
        active[0] = 1


@wp.kernel
def failsafe_advance(active: wp.array(dtype=wp.int32), hits: wp.array(dtype=wp.int32),
                     pass_index: wp.array(dtype=wp.int32), counts: wp.array(dtype=wp.int32), last_pass: int,
                     later: wp.array(dtype=wp.int32), lists: int, list_need: wp.array(dtype=wp.int32),
                     list_overflow: wp.array(dtype=wp.int32), list_counts: wp.array(dtype=wp.int32),
                     ran: wp.array(dtype=wp.int32)):
    """End of a fail-safe pass (one thread): stop when it found nothing or was the last one
    (which reverted every node), else count the revert and go on with the hits cleared.
    counts[0] = passes that reverted nodes, counts[1] = whole-cloth reverts (cumulative).
    later = 1: the next contact pass is not the substep's first. lists != 0: lists_advance.
    ran = 1: a fail-safe pass ran in this substep (record_passes)."""
    if active[0] == 0:
        return
    ran[0] = 1
    later[0] = 1
    if lists != 0:
        lists_advance(list_need, list_overflow, list_counts)
    if hits[0] == 0:
        active[0] = 0
        return
    counts[0] = counts[0] + 1
    if pass_index[0] == last_pass:
        counts[1] = counts[1] + 1
        active[0] = 0
    pass_index[0] = pass_index[0] + 1
    hits[0] = 0


@wp.func
def lists_advance(list_need: wp.array(dtype=wp.int32), list_overflow: wp.array(dtype=wp.int32),
                  list_counts: wp.array(dtype=wp.int32)):
    """End of a contact pass with candidate lists: count it (list_counts = passes that built
    the lists, passes that read them, passes whose build overflowed a list), and the next
    pass builds them again only after an overflow (or when swept_tri_boxes_if finds a node
    beyond its margin)."""
    if list_need[0] != 0:
        list_counts[0] = list_counts[0] + 1
    else:
        list_counts[1] = list_counts[1] + 1
    if list_overflow[0] != 0:
        list_counts[2] = list_counts[2] + 1
    list_need[0] = list_overflow[0]
    list_overflow[0] = 0


@wp.kernel
def resolve_advance(active: wp.array(dtype=wp.int32), changed: wp.array(dtype=wp.int32),
                    iteration: wp.array(dtype=wp.int32), iterations: int, later: wp.array(dtype=wp.int32),
                    lists: int, list_need: wp.array(dtype=wp.int32), list_overflow: wp.array(dtype=wp.int32),
                    list_counts: wp.array(dtype=wp.int32)):
    """End of a collision iteration (one thread): go on only while the iteration moved a node
    (an iteration that moves nothing leaves the next one the same input, so it would move
    nothing either) and fewer than `iterations` ran. later = 1: the next pass is
    not the substep's first. lists != 0: lists_advance."""
    if active[0] == 0:
        return
    later[0] = 1
    if lists != 0:
        lists_advance(list_need, list_overflow, list_counts)
    iteration[0] = iteration[0] + 1
    if changed[0] == 0 or iteration[0] >= iterations:
        active[0] = 0
    changed[0] = 0


@wp.kernel
def record_passes(iteration: wp.array(dtype=wp.int32), iterations: int, fs_pass: wp.array(dtype=wp.int32),
                  fs_last: int, use_failsafe: int, last: wp.array(dtype=wp.int32), window: wp.array(dtype=wp.int32),
                  resolve_active: wp.array(dtype=wp.int32), resolve_changed: wp.array(dtype=wp.int32),
                  fs_active: wp.array(dtype=wp.int32), fs_hits: wp.array(dtype=wp.int32),
                  later: wp.array(dtype=wp.int32), fs_ran: wp.array(dtype=wp.int32), fs_arm: int):
    """End of `resolve` (one thread): the passes of this substep's device loops into
    last = (collision iterations, fail-safe passes) and the running window = (substeps, sum and
    max of the collision iterations, sum and max of the fail-safe passes, substeps whose
    collision iterations reached the cap), read by `BridsonCollisions.pass_stats`; then both
    loops are armed for the next substep (running, pass 0, no hit; the fail-safe with
    fs_arm = 0 not running: arm_failsafe starts it where a node is dirty)."""
    it = iteration[0]
    fs = int(0)
    if use_failsafe != 0 and fs_ran[0] != 0:
        fs = wp.min(fs_pass[0] + 1, fs_last + 1)  # the pass that found nothing, or the last one
    fs_ran[0] = 0
    last[0] = it
    last[1] = fs
    window[0] = window[0] + 1
    window[1] = window[1] + it
    window[2] = wp.max(window[2], it)
    window[3] = window[3] + fs
    window[4] = wp.max(window[4], fs)
    if it >= iterations and iterations > 0:
        window[5] = window[5] + 1
    # arm both loops for the next substep (running, count 0, no flag): no launch of their own
    iteration[0] = 0
    resolve_active[0] = 1
    resolve_changed[0] = 0
    fs_pass[0] = 0
    fs_active[0] = fs_arm
    fs_hits[0] = 0
    later[0] = 0


@wp.kernel
def copy_vec3(src: wp.array(dtype=wp.vec3), dst: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    dst[i] = src[i]


# --------------------------------------------------------------------------------------
class BridsonCollisions:
    """Preallocated BVHs and buffers for the collision passes of one ClothSolver."""

    def __init__(self, cs, scene, colliders, device):
        self.cs = cs
        self.scene = scene
        self.device = d = device
        p = scene.collision
        self.iterations = int(p.iterations)
        self.self_collision = bool(p.self_collision)
        self.ccd = bool(p.ccd)
        self._side = side_stream(d, bool(getattr(p, "concurrent_contacts", False)))
        """Second CUDA stream for the edge tests of a pass (CollisionParams.concurrent_contacts), or None."""
        self.edge_block_dim = check_block_dim(getattr(p, "edge_block_dim", 128), "collision.edge_block_dim")
        """Threads per block of the edge_contacts launches (CollisionParams.edge_block_dim)."""
        reg_cap = int(getattr(p, "edge_max_registers", 0))
        if reg_cap not in (0, EDGE_MAX_REGISTERS):
            raise ValueError(f"collision.edge_max_registers must be 0 or {EDGE_MAX_REGISTERS}, got {reg_cap}")
        self.incremental = bool(getattr(p, "incremental", True))
        """Test only the pairs with a dirty node after the substep's first pass
        (CollisionParams.incremental): the same result, fewer tests."""
        self.peel_first = bool(getattr(p, "peel_first_iteration", True))
        """The substep's first collision iteration ahead of the loop (CollisionParams.peel_first_iteration)."""
        self.skip_refits = bool(getattr(p, "skip_unchanged_refits", False))
        """Refit a triangle BVH only where its stale flag is up (CollisionParams.skip_unchanged_refits)."""
        self.early_static = bool(getattr(p, "static_test_in_iterations", True) and self.incremental
                                 and self.self_collision and self.ccd)
        """The collision iterations' edge walk runs the fail-safe's static test too, so the
        fail-safe's first pass tests only the pairs with a dirty node
        (CollisionParams.static_test_in_iterations; needs incremental passes)."""
        self.failsafe_gated = bool(self.early_static and self.iterations > 0)
        """The fail-safe runs only where a node is dirty at its start (arm_failsafe; with
        early_static, whose iterations leave a clean node's pairs nothing to find)."""
        self.failsafe_ran = wp.zeros(1, dtype=wp.int32, device=device)
        """1 once a fail-safe pass ran in the current substep [-], shape [1], int32."""
        self.static_hits = wp.zeros(1, dtype=wp.int32, device=device)
        """Static-test hits found by the collision iterations (early_static), cumulative [count],
        shape [1], int32 (read by `stats()`)."""
        N, T = cs.node_count, cs.tri_count
        self.owns_colliders = False
        if colliders is None and scene.colliders:
            from ..colliders import ColliderSet

            colliders = ColliderSet(scene.colliders, d)
            self.owns_colliders = True
        self.colliders = colliders if (colliders is not None and colliders.triangle_count > 0) else None
        self.thickness = wp.array(cs.node_thickness, dtype=float, device=d)
        """Collision thickness per node [m], shape [N], float32."""
        self.friction = wp.array(cs.node_friction, dtype=float, device=d)
        """Friction coefficient per node [-], shape [N], float32 (wet friction rewrites it every
        substep, adhesion_lin2014.py eq. A6)."""
        self.adhesion_push = wp.zeros(N, dtype=float, device=d)
        """Adhesive load of wet bonds as a normal displacement h^2 F_adh / m [m], shape [N],
        float32: added to the Coulomb budget of contact responses (adhesion_lin2014.py eq. A7)."""
        self.pad = 0.0
        """Growth of the cloth triangles' swept boxes [m]: none. Every query into the triangle
        BVH grows its own box by the reach it needs (a vertex by its thickness h, the proximity
        range; an edge by h >= the continuous tests' eta; the fail-safe's static test by
        static_eps), which is enough for any triangle within that reach. Growing the triangle
        boxes by the thickness as well (before issue 7) doubled the reach, and the candidates
        beyond h, about half of them in a flat sheet, could only be rejected."""
        self.ccd_cull = 1.0 + CCD_CULL_MARGIN
        """Distance cull of the continuous tests, in units of their eta [-] (CCD_CULL_MARGIN; a
        huge value turns the cull off)."""
        self.static_eps = STATIC_EPS * float(cs.node_thickness.min()) if N else 0.0
        """Tolerance of the fail-safe's static edge-triangle test [m]."""
        self.dx = wp.zeros(N, dtype=wp.vec3, device=d)
        self.cnt = wp.zeros(N, dtype=float, device=d)
        self.flag = wp.zeros(N, dtype=wp.int32, device=d)
        """1 where a pair of node i was found colliding in the current pass [-], shape [N], int32:
        in a fail-safe pass the nodes to revert (cleared by revert_flagged); in a collision
        iteration with incremental passes the nodes of a pair with a hit or a correction,
        folded into the next pass's `dirty` and cleared by the per-node kernel that writes it."""
        self.support = wp.ones(N, dtype=float, device=d)
        """Inverse-mass factor of each node in the cloth-cloth responses [-], shape [N], float32:
        SUPPORT_SCALE where the last collider pass found the node touching a collider, else 1."""
        self.hits = wp.zeros(1, dtype=wp.int32, device=d)
        """Continuous-collision hits counted since the last `stats()` read [count]."""
        self.failsafe_hits = wp.zeros(1, dtype=wp.int32, device=d)
        """Collisions found by the current fail-safe pass [count], shape [1], int32."""
        self.failsafe_active = wp.ones(1, dtype=wp.int32, device=d)
        """1 while the fail-safe loop runs (the loop condition, device_loops.py) [-], shape [1], int32
        (armed at construction and again by record_passes at the end of every substep)."""
        self.failsafe_pass = wp.zeros(1, dtype=wp.int32, device=d)
        """Index of the current fail-safe pass [count], shape [1], int32."""
        self.failsafe_counts = wp.zeros(2, dtype=wp.int32, device=d)
        """Fail-safe passes that reverted nodes, and whole-cloth reverts, since construction
        [count], shape [2], int32 (read by `stats()` only)."""
        self.edge_hits = wp.zeros(1, dtype=wp.int32, device=d)
        """Continuous cloth-edge vs collider-edge hits, cumulative [count], shape [1], int32."""
        self.inside_hits = wp.zeros(1, dtype=wp.int32, device=d)
        """Vertices the final collider pass found inside a collider, cumulative [count], shape [1], int32."""
        self.resolve_active = wp.ones(1, dtype=wp.int32, device=d)
        """1 while the collision iterations go on (the loop condition) [-], shape [1], int32
        (armed like failsafe_active)."""
        self.resolve_changed = wp.zeros(1, dtype=wp.int32, device=d)
        """1 when the current collision iteration moved a node [-], shape [1], int32."""
        self.resolve_iteration = wp.zeros(1, dtype=wp.int32, device=d)
        """Index of the current collision iteration [count], shape [1], int32."""
        self.pass_last = wp.zeros(2, dtype=wp.int32, device=d)
        """Passes of the last substep: collision iterations, fail-safe passes [count], shape [2],
        int32 (written on the device at the end of `resolve`, read by `pass_stats`)."""
        self.pass_window = wp.zeros(6, dtype=wp.int32, device=d)
        """Since the last `pass_stats(reset=True)`: substeps, sum and max of the collision
        iterations, sum and max of the fail-safe passes, substeps whose collision iterations
        reached `iterations` [count], shape [6], int32 (device; one thread adds per substep)."""
        self._on = wp.ones(1, dtype=wp.int32, device=d)
        """Constant 1: the `active` flag of kernels outside the fail-safe loop, shape [1], int32."""
        self.edges = wp.array(cs.edges, dtype=wp.vec2i, device=d)
        self.tri_edges = wp.array(owned_triangle_edges(cs.tri_indices.numpy().reshape(-1, 3), cs.edges),
                                  dtype=wp.vec3i, device=d)
        """Edges owned by each triangle (edge ids of (v0, v1), (v1, v2), (v2, v0); -1 where the
        edge belongs to an earlier triangle), shape [T], vec3i: the edge-edge test finds its
        candidates in the triangle BVH, each edge once, through its owner."""
        self.tri_lower = wp.zeros(T, dtype=wp.vec3, device=d)
        self.tri_upper = wp.zeros(T, dtype=wp.vec3, device=d)
        # ---- incremental passes (CollisionParams.incremental); tiny placeholders when off
        ni = N if self.incremental else 1
        self.dirty = wp.ones(ni, dtype=wp.int32, device=d)
        """1 where node i is dirty in this contact pass [-], shape [N], int32: its end position
        changed since the last contact pass, or a pair of it had a hit or a correction there.
        Only the pairs with a dirty node are tested after the substep's first pass (which tests
        all): a pair of clean nodes would repeat its last test bit for bit, and that test found
        no hit and asked no correction. Written by the per-node kernel that runs last before
        each pass (collide_colliders, apply_corrections without colliders, revert_flagged)."""
        self.col_moved = wp.ones(ni, dtype=wp.int32, device=d)
        """1 where node i's last collider test changed its end position [-], shape [N], int32."""
        self.later = wp.zeros(1, dtype=wp.int32, device=d)
        """1 once the substep's first contact pass has run [-], shape [1], int32 (set by
        resolve_advance / failsafe_advance, cleared by record_passes): the first pass tests
        everything, and this is the condition of the dirty-triangle BVH refit."""
        # ---- candidate lists (CollisionParams.candidate_lists); tiny placeholders when off
        E = int(cs.edges.shape[0])
        in_tri = np.zeros(N, bool)
        if T:
            in_tri[cs.tri_indices.numpy()] = True
        self.lists = bool(getattr(p, "candidate_lists", False) and self.self_collision and T and E and in_tri.all())
        """Keep each query's candidates from the BVH walk of the substep's first contact pass and
        read them in the later passes (CollisionParams.candidate_lists): the same pairs, no walk
        and no refit while every node stays within `list_margin` of where the lists were
        built. Off where some node is in no triangle (its moves would go unseen)."""
        self.list_capacity = int(getattr(p, "list_capacity", 64))
        """Candidates kept per cloth vertex and per cloth edge [count]; a query with more
        makes the next pass walk the BVH again (`list_counts`[2])."""
        th_max = float(cs.node_thickness.max()) if N else 0.0
        self.list_margin = float(getattr(p, "list_margin", 0.5)) * th_max
        """How far [m] an end position may move beyond its sweep at the lists' build before
        they are built again: the lists' query boxes are grown by twice this."""
        lcap = self.list_capacity if self.lists else 1
        self.vt_list = wp.zeros(N * lcap if self.lists else 1, dtype=wp.int32, device=d)
        """Candidate triangles of each cloth vertex from the last build, shape [N x capacity], int32."""
        self.vt_count = wp.zeros(N if self.lists else 1, dtype=wp.int32, device=d)
        """Candidates kept per vertex [count], shape [N], int32."""
        self.ee_list = wp.zeros(E * lcap if self.lists else 1, dtype=wp.int32, device=d)
        """Candidate triangles of each cloth edge (their owned edges for the edge-edge tests,
        themselves for the fail-safe's static test), shape [E x capacity], int32."""
        self.ee_count = wp.zeros(E if self.lists else 1, dtype=wp.int32, device=d)
        """Candidates kept per edge [count], shape [E], int32."""
        self.x0_ref = wp.zeros(N if self.lists else 1, dtype=wp.vec3, device=d)
        """Start positions of the substep of the lists' build [m], shape [N], vec3."""
        self.x_ref = wp.zeros(N if self.lists else 1, dtype=wp.vec3, device=d)
        """End positions at the lists' build [m], shape [N], vec3."""
        self.list_need = wp.ones(1, dtype=wp.int32, device=d)
        """1 when the current contact pass builds the lists (walks the BVH) [-], shape [1], int32:
        the condition of the triangle BVH's refit with lists."""
        self.list_overflow = wp.zeros(1, dtype=wp.int32, device=d)
        """1 when a list of the current pass's build overflowed [-], shape [1], int32."""
        self.list_counts = wp.zeros(3, dtype=wp.int32, device=d)
        """Contact passes that built the lists, that read them, whose build overflowed one,
        cumulative [count], shape [3], int32 (read by `stats()`)."""
        dirty_boxes = self.incremental and not self.lists
        self._vertex_kernel = vertex_contacts_listed if self.lists else vertex_contacts
        """The vertex-test kernel, with or without the candidate lists compiled in."""
        self._edge_kernel = ((edge_contacts_listed_capped if reg_cap else edge_contacts_listed) if self.lists
                             else (edge_contacts_capped if reg_cap else edge_contacts))
        """The edge-test kernel: with or without the lists, register-capped or not
        (CollisionParams.edge_max_registers)."""
        # deterministic mode: the contact corrections record 4 times per responding pair, in
        # loops over candidates (solver/determinism.py); a no-op otherwise
        for k in (self._vertex_kernel, self._edge_kernel):
            raise_record_bound(k, CONTACT_RECORDS)
        self.dirty_lower = wp.zeros(T if dirty_boxes else 1, dtype=wp.vec3, device=d)
        self.dirty_upper = wp.zeros(T if dirty_boxes else 1, dtype=wp.vec3, device=d)
        """Swept boxes of the triangles with a dirty node, empty boxes elsewhere [m], shape [T], vec3."""
        self._stale = wp.ones(2, dtype=wp.int32, device=d)
        """1 where a BVH's leaf boxes changed since its last refit [-], shape [2], int32: [0] the
        triangle BVH (tri_lower / tri_upper), [1] the dirty-triangle BVH. With skip_refits set by
        the box kernel (swept_tri_boxes_if), cleared by the refit (`_refit`): a pass whose boxes
        are those of the last refit skips it on the GPU (a conditional graph node; an eager pass
        refits). Without skip_refits it stays 1 and is never read."""
        self.tri_stale = self._stale[0:1]
        """The triangle BVH's flag of `_stale`, shape [1], int32."""
        self.dirty_stale = self._stale[1:2]
        """The dirty-triangle BVH's flag of `_stale`, shape [1], int32."""
        self._boxes(cs.x, cs.x, self._on)
        ctor = str(getattr(p, "bvh_constructor", "auto"))
        if ctor not in ("auto", "sah", "median", "lbvh"):
            raise ValueError(f"collision.bvh_constructor must be auto, sah, median or lbvh, got {ctor!r}")
        self.bvh_constructor = None if ctor == "auto" else ctor
        """Construction of the cloth triangle BVHs (CollisionParams.bvh_constructor; None: Warp's
        default, SAH on the CPU, LBVH on CUDA). Built once from the rest boxes, then refit."""
        self.tri_bvh = wp.Bvh(self.tri_lower, self.tri_upper, constructor=self.bvh_constructor)
        self.dirty_bvh = None
        """BVH over dirty_lower / dirty_upper (the topology of tri_bvh: built from the same
        boxes, then refit): the candidates of a clean vertex or edge (none with candidate
        lists: a clean query filters its list)."""
        if dirty_boxes and T:
            wp.copy(self.dirty_lower, self.tri_lower)
            wp.copy(self.dirty_upper, self.tri_upper)
            self.dirty_bvh = wp.Bvh(self.dirty_lower, self.dirty_upper, constructor=self.bvh_constructor)
        if self.colliders is not None:
            c = self.colliders
            self.col_x0 = wp.clone(c.vertices)
            """Collider vertices at the start of the substep [m], shape [Vc], vec3."""
            CT = c.triangle_count
            self.col_lower = wp.zeros(CT, dtype=wp.vec3, device=d)
            self.col_upper = wp.zeros(CT, dtype=wp.vec3, device=d)
            # unique collider edges, each with the largest thickness / friction of its triangles
            ctri = c.triangles.numpy().reshape(-1, 3).astype(np.int64)
            directed = np.concatenate([ctri[:, [0, 1]], ctri[:, [1, 2]], ctri[:, [2, 0]]])
            directed.sort(axis=1)
            cedges, inv = np.unique(directed, axis=0, return_inverse=True)
            inv = inv.reshape(-1)
            tri_of = np.tile(np.arange(CT), 3)
            ce_thick = np.zeros(len(cedges), np.float32)
            ce_fric = np.zeros(len(cedges), np.float32)
            np.maximum.at(ce_thick, inv, c.tri_thickness.numpy()[tri_of])
            np.maximum.at(ce_fric, inv, c.tri_friction.numpy()[tri_of])
            self.col_edges = wp.array(cedges.astype(np.int32), dtype=wp.vec2i, device=d)
            """Unique collider edges (vertex index pairs into ColliderSet.vertices), shape [Ec], vec2i."""
            self.col_edge_thickness = wp.array(ce_thick, dtype=float, device=d)
            """Collider thickness per collider edge (max of its triangles) [m], shape [Ec], float32."""
            self.col_edge_friction = wp.array(ce_fric, dtype=float, device=d)
            """Friction coefficient per collider edge (max of its triangles) [-], shape [Ec], float32."""
            self.col_pad = float(ce_thick.max()) if len(ce_thick) else 0.0
            """Growth of the collider boxes: the largest collider thickness [m]."""
            self.col_edge_lower = wp.zeros(len(cedges), dtype=wp.vec3, device=d)
            self.col_edge_upper = wp.zeros(len(cedges), dtype=wp.vec3, device=d)
            self._col_boxes()
            self.col_bvh = wp.Bvh(self.col_lower, self.col_upper)
            self.col_edge_bvh = wp.Bvh(self.col_edge_lower, self.col_edge_upper)
            """Swept boxes of the collider edges (previous -> current position), refit per substep
            for animated colliders, never for static ones."""

    # ----------------------------------------------------------------------------------
    @property
    def failsafe_reverts(self) -> int:
        """Fail-safe passes that had to revert nodes, since construction [count] (reads the device)."""
        return int(self.failsafe_counts.numpy()[0])

    @property
    def failsafe_full_reverts(self) -> int:
        """Substeps in which the fail-safe reverted the whole cloth [count] (reads the device)."""
        return int(self.failsafe_counts.numpy()[1])

    def _boxes(self, x0, x1, active):
        cs = self.cs
        if cs.tri_count:
            wp.launch(swept_tri_boxes_if, dim=cs.tri_count, device=self.device,
                      inputs=[x0, x1, cs.tri_indices, self.pad, active, int(self.incremental and not self.lists),
                              self.dirty, self.tri_lower, self.tri_upper, self.dirty_lower, self.dirty_upper,
                              int(self.lists), self.list_margin, self.x0_ref, self.x_ref, self.list_need,
                              int(self.skip_refits), self._stale])

    def _col_boxes(self):
        """Swept boxes of the collider triangles and edges, grown by the collider thickness (one launch)."""
        c = self.colliders
        CE = self.col_edges.shape[0]
        wp.launch(swept_boxes, dim=max(c.triangle_count, CE), device=self.device,
                  inputs=[self.col_x0, c.vertices, c.triangles, self.col_edges, c.triangle_count, CE, self.col_pad,
                          self._on],
                  outputs=[self.col_lower, self.col_upper, self.col_edge_lower, self.col_edge_upper])

    def update_control(self, t: float):
        if self.owns_colliders and self.colliders is not None:
            self.colliders.update(t)

    # ----------------------------------------------------------------------------------
    def _collider_pass(self, x0, x1, inside_only: int = 0, active=None):
        c = self.colliders
        cs = self.cs
        wp.launch(collide_colliders, dim=cs.node_count, device=self.device, block_dim=cs.node_block_dim,
                  inputs=[x0, x1, cs.node_inv_mass_scale, self.thickness, self.friction, self.col_x0, c.vertices,
                          c.triangles, c.tri_thickness, c.tri_friction, self.col_bvh.id, c.mesh.id, inside_only,
                          self.adhesion_push, RESOLVE_TOL, self.ccd_cull, CONTACT_RELAX, SUPPORT_SCALE, self._on if active is None else active,
                          int(self.incremental and not inside_only), self.later, self.col_moved, self.flag,
                          self.dirty],
                  outputs=[self.dx, self.cnt, self.inside_hits if inside_only else self.hits, self.resolve_changed,
                           self.support])

    def _refit(self, bvh, stale):
        """Refit `bvh` and clear its stale flag (the body of a conditional node on the GPU)."""
        bvh.refit()
        wp.launch(clear_flag, dim=1, device=self.device, inputs=[stale])

    def _refit_dirty(self):
        """The dirty-triangle BVH's refit where its boxes changed since the last one."""
        run_if(self.dirty_stale, self._refit, bvh=self.dirty_bvh, stale=self.dirty_stale)

    def _contacts(self, x0, x1, respond: int, active):
        """The contact tests of one pass, in two launches (vertex_contacts, edge_contacts): respond = 1 (a
        collision iteration): cloth edges vs collider edges (COLLIDER_EDGE_EDGE) and cloth vs
        cloth, corrections left in dx / cnt for the next collider pass (or applied at once
        without colliders); respond = 0 (fail-safe): the cloth-cloth detection only."""
        cs = self.cs
        d = self.device
        E = self.edges.shape[0]
        c = self.colliders
        col_ee = int(respond != 0 and c is not None and COLLIDER_EDGE_EDGE and E > 0 and self.col_edges.shape[0] > 0)
        self_vt = int(self.self_collision)
        self_ee = int(self.self_collision and self.ccd and E > 0)
        edge_tests = bool(E and (col_ee or self_ee or (respond == 0 and self_vt)))
        if not (col_ee or self_vt or self_ee):
            return
        inc = int(self.incremental)
        if self.self_collision:
            self._boxes(x0, x1, active)
            if self.lists:  # (only a pass that builds the lists walks the BVH)
                run_if(self.list_need, self.tri_bvh.refit)
            elif self.skip_refits:  # swept boxes (x0 -> x1); none changed since the last refit: no refit
                run_if(self.tri_stale, self._refit, bvh=self.tri_bvh, stale=self.tri_stale)
            else:
                self.tri_bvh.refit()  # swept boxes (x0 -> x1); the queries grow their own boxes
            if inc and self.dirty_bvh is not None:
                # (every node is dirty in the substep's first pass: nothing queries this BVH there)
                run_if(self.later, self._refit_dirty if self.skip_refits else self.dirty_bvh.refit)
        hits = self.hits if respond else self.failsafe_hits
        args = [x0, x1, cs.node_count, cs.tri_indices, self.edges, self.tri_edges, cs.node_inv_mass_scale,
                cs.node_solid_mass, cs.node_liquid_mass, self.thickness, self.friction, self.adhesion_push,
                self.tri_bvh.id, self_vt, int(self.ccd), respond, self_ee, self.static_eps, col_ee,
                self.col_x0 if c is not None else x0, c.vertices if c is not None else x0,
                self.col_edges if c is not None else self.edges,
                self.col_edge_thickness if c is not None else self.thickness,
                self.col_edge_friction if c is not None else self.thickness,
                self.col_edge_bvh.id if c is not None else wp.uint64(0), RESOLVE_TOL, self.ccd_cull, self.support,
                active, inc, self.dirty, self.dirty_bvh.id if self.dirty_bvh is not None else self.tri_bvh.id,
                self.failsafe_pass, self.later,
                self.dx, self.cnt, self.flag, hits, self.edge_hits, self.resolve_changed,
                self.list_capacity, 2.0 * self.list_margin, self.tri_lower, self.tri_upper,
                self.vt_list, self.vt_count, self.ee_list, self.ee_count, self.x0_ref, self.x_ref, self.list_need,
                self.list_overflow, int(self.early_static), self.static_hits]
        join = None
        if self_vt:  # the edge tests may run beside them: they share no write but the atomic sums
            join = run_beside(self._side if edge_tests else None, d,
                              lambda: wp.launch(self._vertex_kernel, dim=cs.node_count, device=d, inputs=args,
                                                block_dim=cs.node_block_dim))
        if edge_tests:
            wp.launch(self._edge_kernel, dim=E, device=d, inputs=args, block_dim=self.edge_block_dim)
        if join is not None:
            join()
        if respond and c is None:
            wp.launch(apply_corrections, dim=cs.node_count, device=d,
                      inputs=[x1, self.dx, self.cnt, CONTACT_RELAX, inc, active, self.flag, self.dirty])

    def _resolve_iteration(self, x0, x1):
        """One collision iteration (collider pass, contact tests), a no-op once the loop has
        ended; then the loop state is updated on the device."""
        if self.colliders is not None:
            self._collider_pass(x0, x1, 0, self.resolve_active)  # (applies the previous pass's corrections first)
        self._contacts(x0, x1, 1, self.resolve_active)
        wp.launch(resolve_advance, dim=1, device=self.device,
                  inputs=[self.resolve_active, self.resolve_changed, self.resolve_iteration, self.iterations,
                          self.later, int(self.lists), self.list_need, self.list_overflow, self.list_counts])

    def _failsafe_pass(self, x0, x1):
        """One fail-safe pass, entirely on the device: detect the remaining cloth-cloth
        collisions, revert their nodes (all nodes in the last pass), update the loop state."""
        cs = self.cs
        self._contacts(x0, x1, 0, self.failsafe_active)
        wp.launch(revert_flagged, dim=cs.node_count, device=self.device,
                  inputs=[x0, x1, self.flag, cs.node_inv_mass_scale, self.failsafe_active, self.failsafe_hits,
                          self.failsafe_pass, FAILSAFE_PASSES, int(self.incremental), self.dirty])
        wp.launch(failsafe_advance, dim=1, device=self.device,
                  inputs=[self.failsafe_active, self.failsafe_hits, self.failsafe_pass, self.failsafe_counts,
                          FAILSAFE_PASSES, self.later, int(self.lists), self.list_need, self.list_overflow,
                          self.list_counts, self.failsafe_ran])

    def resolve(self, x0, x1, h: float, mark=None):
        """Make the move x0 -> x1 (both [m], vec3[N]) collision-free; x1 is modified in place.

        mark: optional `mark(stage_name)` (the benchmark's profiler): called after the
        collision iterations ("cloth_collision_iterations") and after the fail-safe passes
        ("cloth_failsafe"); what is left of the stage (the moving colliders' boxes, the final
        collider passes) is the caller's "cloth_collisions"."""
        mark = mark or (lambda name: None)
        cs = self.cs
        d = self.device
        moving = self.colliders is not None and getattr(self.colliders, "animated", True)
        if moving:  # (static colliders: col_x0 = vertices always, boxes and BVH never change)
            self._col_boxes()
            self.col_bvh.refit()
        # ---- `iterations` collision iterations, fewer when one of them moves nothing (then
        # every later one would see the same input and move nothing either): on the device
        # (the loop state was armed by the previous substep's record_passes, or at construction)
        if self.iterations > 0 and (self.colliders is not None or self.self_collision):
            if self.peel_first:  # (resolve_active is 1 here: armed by record_passes / at construction)
                self._resolve_iteration(x0=x0, x1=x1)
                if self.iterations > 1:
                    run_while(self.resolve_active, self._resolve_iteration, self.iterations - 1, x0=x0, x1=x1)
            else:
                run_while(self.resolve_active, self._resolve_iteration, self.iterations, x0=x0, x1=x1)
        mark("cloth_collision_iterations")
        if self.colliders is not None:
            self._collider_pass(x0, x1)
        # ---- fail-safe: while a cloth-cloth collision remains, revert its nodes; at most
        # FAILSAFE_PASSES + 1 passes. The loop runs on the device (a conditional graph node
        # while capturing, else fixed passes that are no-ops once the flag is 0): no host read.
        if self.self_collision and self.ccd:
            if self.failsafe_gated:  # (dirty is final here: the pass above or the last iteration wrote it)
                wp.launch(arm_failsafe, dim=cs.node_count, device=d, block_dim=cs.node_block_dim,
                          inputs=[self.dirty, self.failsafe_active])
            run_while(self.failsafe_active, self._failsafe_pass, FAILSAFE_PASSES + 1, x0=x0, x1=x1)
        mark("cloth_failsafe")
        if self.colliders is not None:
            # no vertex ends inside a collider: reverted nodes that a moving collider has
            # swallowed are projected out (static colliders never need this)
            self._collider_pass(x0, x1, 1)
        if moving:
            wp.launch(copy_vec3, dim=self.colliders.vertex_count, device=d,
                      inputs=[self.colliders.vertices], outputs=[self.col_x0])
        use_failsafe = int(self.self_collision and self.ccd)
        wp.launch(record_passes, dim=1, device=d,
                  inputs=[self.resolve_iteration, self.iterations, self.failsafe_pass, FAILSAFE_PASSES, use_failsafe,
                          self.pass_last, self.pass_window, self.resolve_active, self.resolve_changed,
                          self.failsafe_active, self.failsafe_hits, self.later, self.failsafe_ran,
                          int(not self.failsafe_gated)])  # (fs_arm: 0 = arm_failsafe starts the fail-safe)

    def pass_stats(self, reset: bool = True) -> dict:
        """Passes of the collision loops (reads the device; never inside a substep): the last
        substep's `collision_iterations` / `failsafe_passes`, and over the substeps since the
        previous reset `collision_substeps`, `collision_iterations_mean` / `_max`,
        `failsafe_passes_mean` / `_max`, `collision_iterations_at_cap` (substeps that used all
        `iterations`). reset=True starts a new window (one memset)."""
        last = self.pass_last.numpy()
        w = self.pass_window.numpy()
        n = int(w[0])
        out = {
            "collision_iterations": int(last[0]),
            "failsafe_passes": int(last[1]),
            "collision_substeps": n,
            "collision_iterations_mean": float(w[1]) / n if n else 0.0,
            "collision_iterations_max": int(w[2]),
            "failsafe_passes_mean": float(w[3]) / n if n else 0.0,
            "failsafe_passes_max": int(w[4]),
            "collision_iterations_at_cap": int(w[5]),
        }
        if reset:
            self.pass_window.zero_()
        return out

    # ----------------------------------------------------------------------------------
    def stats(self) -> dict:
        """Host counters (reads the device; never called inside a substep)."""
        counts = self.failsafe_counts.numpy()
        lc = self.list_counts.numpy() if self.lists else None
        return {
            "ccd_hits": int(self.hits.numpy()[0]),
            "failsafe_reverts": int(counts[0]),
            "failsafe_full_reverts": int(counts[1]),
            "collider_inside_projections": int(self.inside_hits.numpy()[0]),
            "collider_edge_hits": int(self.edge_hits.numpy()[0]),
            "iteration_static_hits": int(self.static_hits.numpy()[0]),
            **({"list_builds": int(lc[0]), "list_reads": int(lc[1]), "list_overflows": int(lc[2])}
               if self.lists else {}),
        }

    def state_dict(self) -> dict:
        if self.colliders is None:
            return {}
        return {"collider_x0": self.col_x0.numpy().copy()}

    def load_state_dict(self, d: dict):
        if self.colliders is not None and "collider_x0" in d:
            self.col_x0.assign(np.asarray(d["collider_x0"], np.float32))
