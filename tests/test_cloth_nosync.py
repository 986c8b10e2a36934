"""The cloth substep never needs the host (issue 7): no read-back of a device value, no
allocation, the same launches whatever the device found, and a substep recorded once in a
graph (Warp's CPU capture: the fail-safe loop and the wet-bond branch become conditional
nodes) replays bit for bit like the eager launches — also through fail-safe reverts and
whole-cloth reverts."""


import numpy as np
import pytest
import warp as wp

from nosync_helpers import _count_launches, _no_host_round_trip

import wick.solver.cloth.collisions_bridson2002 as bridson
from wick.io.sampling import triangulate_collider
from wick.solver.cloth.solver import ClothSolver
from wick.solver.spec import ClothSpec, ColliderSpec, SceneSpec

from cloth_helpers import edge_triangle_intersections, grid


def _buckling_sheet(device, pd_split: bool = True, incremental: bool = True, persistent: bool = False):
    """The wavy vertical sheet of test_cloth_collisions that folds onto itself on the ground:
    self-collision, CCD, fail-safe reverts, a collider, and wet bonds (saturation 0.9)."""
    n = 12
    g, t = grid(n, 0.4)
    v = np.stack([g[:, 0] - 0.2, g[:, 2] + 0.01, 0.03 * np.sin(7.0 * g[:, 2])], 1).astype(np.float32)
    ground = ColliderSpec(name="ground", kind="plane", center=(0.0, 0.0, 0.0), normal=(0.0, 1.0, 0.0), size=2.0)
    ground.vertices, ground.triangles = triangulate_collider(ground, 0.01)
    sc = SceneSpec(cloths=[ClothSpec("c", v, t, initial_saturation=0.9)], colliders=[ground])
    sc.cloth.pd_split = pd_split
    sc.cloth.persistent_loops = persistent
    sc.collision.incremental = incremental
    return ClothSolver(sc, device), t, sc.frame_dt / sc.substeps


def test_substep_reads_nothing_back_allocates_nothing_and_launches_the_same(device):
    s, tri, dt = _buckling_sheet(device)
    s.step(dt)  # kernels compiled and loaded
    launches = []
    with _no_host_round_trip(), _count_launches(launches):
        for _ in range(120):  # 0.5 s: the sheet buckles and folds
            launches.append(0)
            s.step(dt)
    x = s.x.numpy()
    st = s.collisions.stats()
    # the loops that used to ask the host did their work on the device ...
    assert st["ccd_hits"] > 0 and st["failsafe_reverts"] > 0
    # ... and the result is still collision-free: no edge crosses a triangle, the ground holds
    assert edge_triangle_intersections(x, s.edges, tri) == 0
    assert x[:, 1].min() >= 0.0019
    assert x[:, 1].max() < 0.3  # it did fall and fold
    # the same launches every substep, with or without collisions, reverts or bonds: nothing
    # on the host depends on what the device found
    assert len(set(launches)) == 1
    print(f"\nwp.launch calls per eager cloth substep: {launches[0]}")


@pytest.mark.parametrize("failsafe_passes", [bridson.FAILSAFE_PASSES, 0])
def test_recorded_substep_replays_bitwise_like_eager_launches(device, monkeypatch, failsafe_passes):
    """failsafe_passes = 0: every pass is the last one, so any remaining collision reverts
    the whole cloth (the fail-safe's final branch)."""
    if not wp.get_device(device).is_cpu:
        pytest.skip("bitwise replay is checked on the CPU (deterministic launches)")
    monkeypatch.setattr(bridson, "FAILSAFE_PASSES", failsafe_passes)
    eager, tri, dt = _buckling_sheet(device)
    graph, _, _ = _buckling_sheet(device)
    eager.step(dt)
    graph.step(dt)  # same start, kernels loaded
    with wp.ScopedCapture(device=device) as cap:
        graph.step(dt)  # recorded once, not run
    for k in range(100):
        eager.step(dt)
        wp.capture_launch(cap.graph)
    for name in ("x", "v", "contact_adhesion"):
        assert np.array_equal(getattr(eager, name).numpy(), getattr(graph, name).numpy()), name
    se, sg = eager.collisions.stats(), graph.collisions.stats()
    assert se == sg and se["failsafe_reverts"] > 0
    if failsafe_passes == 0:
        assert se["failsafe_full_reverts"] == se["failsafe_reverts"] > 0
    assert edge_triangle_intersections(graph.x.numpy(), graph.edges, tri) == 0
    assert eager.adhesion.stats() == graph.adhesion.stats()
