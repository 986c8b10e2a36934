"""Launch count of one cloth substep (issue 7): in a CUDA graph every kernel node costs a few
microseconds, so the count is the cost of a cloth with 14.6k nodes. The loops are counted as
the GPU runs them (conditional graph nodes: the device's own trip counts), and every launch is
accounted for by the trip counts the device reports (`ClothSolver.stats()`), so a kernel that
creeps back into a loop body, or a loop that stops converging, fails here. docs/cloth.md
("GPU execution") has the table."""

import collections
import contextlib

import numpy as np
import pytest
import warp as wp

import wick.solver.cloth.adhesion_lin2014 as adhesion
import wick.solver.cloth.collisions_bridson2002 as bridson
import wick.solver.cloth.device_loops as loops
from wick.io.sampling import triangulate_collider
from wick.solver.cloth.solver import ClothSolver
from wick.solver.spec import ClothMaterial, ClothSpec, ColliderSpec, SceneSpec

from cloth_helpers import grid
from test_cloth_nosync import _buckling_sheet


@contextlib.contextmanager
def _gpu_trip_counts(monkeypatch, counts):
    """Count wp.launch, BVH refits and conditional nodes of the substep, with the loops run as
    the GPU's conditional nodes run them (the flag read on the host, test only)."""

    def run_while(flag, body, max_passes, **kw):
        counts["conditional"] += 2  # a kernel setting the condition + the while node
        for _ in range(int(max_passes)):
            if flag.numpy()[0] == 0:
                break
            body(**kw)
            counts["conditional"] += 1  # the condition kernel at the end of the body

    def run_if(flag, body, **kw):
        counts["conditional"] += 2
        if flag.numpy()[0] != 0:
            body(**kw)

    launch, refit = wp.launch, wp.Bvh.refit

    def counted_launch(kernel, *a, **kw):
        counts["launch"] += 1
        return launch(kernel, *a, **kw)

    def counted_refit(self, *a, **kw):
        counts["refit"] += 1
        return refit(self, *a, **kw)

    monkeypatch.setattr(loops, "run_while", run_while)
    monkeypatch.setattr(loops, "run_if", run_if)
    monkeypatch.setattr(bridson, "run_while", run_while)
    monkeypatch.setattr(bridson, "run_if", run_if)
    monkeypatch.setattr(adhesion, "run_if", run_if)
    monkeypatch.setattr(wp, "launch", counted_launch)
    monkeypatch.setattr(wp.Bvh, "refit", counted_refit)
    yield
    monkeypatch.undo()


def _expected(st, pd, bonds, free, split=False, incremental=True, gated=True, persistent=False):
    """Launches and refits of one substep from its trip counts (pins / floor / self-collision /
    CCD / wet cohesion on): predict; adhesion boxes + find_bonds (+ 2 x (8 bond passes + finish)
    + forces + outputs with bonds); one launch per PD iteration (two with cloth_solver.pd_split:
    pd_local + pd_global); one per strain-limit pass;
    momentum (free cloths); per collision iteration collider pass + boxes + vertex and edge
    contacts + advance; the collider pass after them; per fail-safe pass boxes + vertex and edge
    contacts + revert + advance; the
    inside-only collider pass; record_passes; finish; gated (collision.static_test_in_iterations,
    the default): the kernel that starts the fail-safe only where a node is dirty. Refits: the
    wet bonds' boxes, one per contact pass, and with collision.incremental one more per pass
    after the substep's first (the dirty-triangle BVH, behind a branch: no launch of its own).
    persistent (cloth_solver.persistent_loops, the default): all PD iterations are one launch
    and all strain-limit passes another."""
    it, fs = st["collision_iterations"], st["failsafe_passes"]
    pd_launches = 1 if persistent else pd * (2 if split else 1)
    sl_launches = 1 if persistent else st["strain_limit_passes"]
    launches = (1 + 2 + (20 if bonds else 0) + pd_launches + sl_launches + (2 if free else 0)
                + 5 * it + 1 + int(gated) + 5 * fs + 1 + 1 + 1)
    refits = 1 + it + fs + ((it + fs - 1) if incremental else 0)
    return launches, refits


def _check_skipping_counts(counts, st, launches, refits):
    """With collision.skip_unchanged_refits, the counted launches and refits against
    `_expected`'s (its refits are then the most there can be): each contact-pass refit brings
    the clear of its stale flag (one launch); the wet bonds' refit and the substep's first
    contact pass (the PD moved the cloth) always refit, the others only where a box changed."""
    assert 2 <= counts["refit"] <= refits, (counts, st)
    assert counts["launch"] == launches + counts["refit"] - 1, (counts, st)


def _hammock(device, pd_split, skip_refits=False, early_static=True, persistent=False, peel=True):
    n = 12
    v, t = grid(n, 0.6, origin=(-0.3, -0.3), y=0.45)
    floor = ColliderSpec(name="floor", kind="plane", center=(0.0, 0.0, 0.0), normal=(0.0, 1.0, 0.0), size=4.0)
    floor.vertices, floor.triangles = triangulate_collider(floor, 0.01)
    mat = ClothMaterial(areal_density=0.15, stretch_stiffness=1000.0, damping=2.0, thickness=0.004)
    sc = SceneSpec(cloths=[ClothSpec("h", v, t, material=mat, pin_indices=[0, n - 1, n * (n - 1), n * n - 1])],
                   colliders=[floor])
    sc.cloth.pd_split = pd_split
    sc.cloth.persistent_loops = persistent
    sc.collision.skip_unchanged_refits = skip_refits
    sc.collision.static_test_in_iterations = early_static
    sc.collision.peel_first_iteration = peel
    return ClothSolver(sc, device), sc.frame_dt / sc.substeps


def _count_substep(s, dt, monkeypatch):
    counts = collections.Counter()
    with _gpu_trip_counts(monkeypatch, counts):
        s.step(dt)
    return counts, s.stats()


@pytest.mark.parametrize("pd_split", [False, True], ids=["fused", "split"])
def test_resting_cloth_graph_nodes(device, monkeypatch, pd_split):
    """A hanging sheet far from the floor and from itself: one collision iteration, no
    fail-safe pass (no node is dirty after the iteration, so the fail-safe has nothing to
    test: collision.static_test_in_iterations), two strain-limit passes (its edges are within
    their limits), no bond. 51 graph nodes with the fused PD iteration (52 before the
    collision loop's first iteration was peeled: test_peeled_collision_loop_saves_a_node); the split (the
    default) adds exactly one launch per PD iteration, and is still faster on the GPU
    (pd_local / pd_global: 40 registers each, one thread per constraint; docs/performance.md)."""
    s, dt = _hammock(device, pd_split)
    assert s.pd.split is pd_split and s.collisions.failsafe_gated
    for _ in range(30):
        s.step(dt)
    counts, st = _count_substep(s, dt, monkeypatch)
    assert (st["collision_iterations"], st["failsafe_passes"], st["strain_limit_passes"]) == (1, 0, 2)
    assert st["adhesion_passes"] == 0
    launches, refits = _expected(st, s.pd.iterations, bonds=False, free=False, split=pd_split)
    assert (counts["launch"], counts["refit"]) == (launches, refits) == ((55 if pd_split else 35), 2)
    # graph nodes on the GPU: a refit is a memset + a kernel; 12 nodes of conditional overhead
    # (2 while loops, the collision iterations' with its one iteration ahead of it and no trip,
    # the fail-safe's with none; 4 branches: 1 of them the dirty-BVH refit of the incremental
    # contact passes, not taken)
    nodes = counts["launch"] + 2 * counts["refit"] + counts["conditional"]
    assert nodes == (51 + s.pd.iterations if pd_split else 51), nodes  # 83 / 63 with the fail-safe
    # pass (twelfth session); 104 before issue 7's fusions (84 launches, 5 refits); 55 before the
    # vertex / edge contact split (one launch more per pass: 255 -> 119 and 162 registers per thread)


def test_resting_cloth_persistent_loops_graph_nodes(device, monkeypatch):
    """cloth_solver.persistent_loops (off by default: no faster on an H100): the 20 PD iterations are one launch and
    the strain-limit passes another (solver/grid_barrier.py), and the strain limiter's branch
    is gone (its flag is read inside the launch): the resting hammock's substep is 15 launches
    and 2 refits, 29 graph nodes (and the barrier counter's two memsets) against 71 with a
    launch per pass (the split, above)."""
    s, dt = _hammock(device, True, persistent=True)
    assert s.pd.persistent and s.strain_limiter.persistent
    for _ in range(30):
        s.step(dt)
    counts, st = _count_substep(s, dt, monkeypatch)
    assert (st["collision_iterations"], st["failsafe_passes"], st["strain_limit_passes"]) == (1, 0, 2)
    launches, refits = _expected(st, s.pd.iterations, bonds=False, free=False, split=True, persistent=True)
    assert (counts["launch"], counts["refit"]) == (launches, refits) == (15, 2)
    nodes = counts["launch"] + 2 * counts["refit"] + counts["conditional"]
    assert nodes == (51 + s.pd.iterations) - (2 * s.pd.iterations - 1) - (2 - 1) - 2 == 29, nodes


def test_resting_cloth_skips_unchanged_refits(device, monkeypatch):
    """collision.skip_unchanged_refits: the resting hammock's fail-safe pass sees the boxes of
    its collision iteration (nothing moved in between), so both of its refits are skipped; the
    first pass's refit clears its flag (one launch). 2 refits instead of 4 for 3 nodes more
    (6 conditional nodes of the stale tests, one clear, 4 refit nodes less)."""
    s, dt = _hammock(device, True, skip_refits=True, early_static=False)  # (a fail-safe pass, then)
    assert s.collisions.skip_refits and not s.collisions.failsafe_gated
    for _ in range(30):
        s.step(dt)
    counts, st = _count_substep(s, dt, monkeypatch)
    assert (st["collision_iterations"], st["failsafe_passes"], st["strain_limit_passes"]) == (1, 1, 2)
    launches, refits = _expected(st, s.pd.iterations, bonds=False, free=False, split=True, gated=False)
    _check_skipping_counts(counts, st, launches, refits)
    assert (counts["launch"], counts["refit"]) == (60, 2)
    nodes = counts["launch"] + 2 * counts["refit"] + counts["conditional"]
    assert nodes == 59 + 2 * 4 + 16 + 3 - 1  # (the default's 82; - 1: the peeled collision loop)


@pytest.mark.parametrize("skip_refits", [False, True], ids=["refits", "skip-unchanged"])
def test_colliding_wet_sheet_launches_follow_its_trip_counts(device, monkeypatch, skip_refits):
    """The folding wet sheet of test_cloth_nosync (self-contact, fail-safe reverts, wet bonds,
    no pins): every launch is accounted for by the loops' trip counts, substep after substep."""
    s, tri, dt = _buckling_sheet(device)
    s.collisions.skip_refits = skip_refits
    seen = set()
    for k in range(72):
        if k < 48:
            s.step(dt)
            continue
        counts, st = _count_substep(s, dt, monkeypatch)
        bonds = st["adhesion_passes"] > 0
        launches, refits = _expected(st, s.pd.iterations, bonds=bonds, free=True, split=s.pd.split,
                                     gated=s.collisions.failsafe_gated, persistent=s.persistent_loops)
        if skip_refits:
            _check_skipping_counts(counts, st, launches, refits)
        else:
            assert (counts["launch"], counts["refit"]) == (launches, refits), (k, st)
        seen.add((st["collision_iterations"] > 1, st["failsafe_passes"] > 1, bonds))
    assert (True, True, True) in seen  # contacts, reverts and bonds were all exercised
    # before issue 7 the same substep (4 iterations, 3 fail-safe passes, bonds) was 148
    # launches + 15 refits; now 100 + 8 (93 before the vertex / edge contact split)
    st = {"collision_iterations": 4, "failsafe_passes": 3, "strain_limit_passes": 16}
    assert _expected(st, 20, bonds=True, free=True, incremental=False, gated=False) == (100, 8)
    assert _expected(st, 20, bonds=True, free=True) == (101, 14)


def test_peeled_collision_loop_saves_a_node(device, monkeypatch):
    """collision.peel_first_iteration (the default): the resting hammock's one collision
    iteration runs ahead of the loop's conditional node, so the loop's body never runs and its
    condition kernel (one node) is not reached: the same launches and refits, one node less
    than with the iteration inside the loop, and the same cloth."""
    out = []
    for peel in (True, False):
        s, dt = _hammock(device, True, peel=peel)
        assert s.collisions.peel_first is peel
        for _ in range(30):
            s.step(dt)
        counts, st = _count_substep(s, dt, monkeypatch)
        assert st["collision_iterations"] == 1
        out.append((counts["launch"], counts["refit"], counts["conditional"], s.x.numpy()))
    (l1, r1, c1, x1), (l0, r0, c0, x0) = out
    assert (l1, r1) == (l0, r0) and c1 == c0 - 1
    np.testing.assert_array_equal(x1, x0)
