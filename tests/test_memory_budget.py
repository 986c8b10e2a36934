"""Device memory per liquid particle of the seed's full-size scenes (issue 7: <= 2 KB per
liquid particle). The solver allocates everything up front (nothing in the step), so the
arrays reachable from a freshly built `Simulation` are its whole working set; on the H100,
Warp's memory-pool peak was 10 % above this sum (BVH nodes, sort scratch, CUDA graphs:
docs/performance.md), so the arrays get 1800 bytes of the 2048."""

from __future__ import annotations

from pathlib import Path

import pytest
import warp as wp

from wick.pipeline.config import load_config
from wick.pipeline.scene_builder import build_scene
from wick.solver.simulation import Simulation

from coupling_stubs import DEVICE

ARRAY_BUDGET = 1800
"""Bytes of device arrays per liquid particle [B]."""


def device_arrays(root) -> dict:
    """{id: (attribute path, bytes)} of every warp array reachable from `root` through wick
    objects, lists, tuples and dicts (each array counted once)."""
    seen, out = set(), {}

    def visit(obj, path, depth):
        if depth > 8 or id(obj) in seen:
            return
        seen.add(id(obj))
        if isinstance(obj, wp.array):
            out[id(obj)] = (path, int(obj.capacity))
            return
        if isinstance(obj, dict):
            for k, v in obj.items():
                visit(v, f"{path}[{k!r}]", depth + 1)
            return
        if isinstance(obj, (list, tuple)):
            for i, v in enumerate(obj):
                visit(v, f"{path}[{i}]", depth + 1)
            return
        mod = type(obj).__module__ or ""
        if mod.startswith("wick") or mod.startswith("warp"):
            d = getattr(obj, "__dict__", None)
            if d:
                for k, v in d.items():
                    visit(v, f"{path}.{k}", depth + 1)

    visit(root, "sim", 0)
    return out


@pytest.mark.parametrize("shot", ["fig1_full", "fig3_full"])
def test_full_size_scenes_fit_two_kilobytes_per_liquid_particle(shot):
    cfg = load_config(Path(__file__).parents[1] / "configs" / "shots" / f"{shot}.yaml")
    sim = Simulation(build_scene(cfg), DEVICE)
    sim.prime()
    # every particle the sources will emit (fig3_full's jet is still to come after prime)
    n = sum(e.n_per_layer * (e.n_layers if e.kind == "nozzle" else 1) for e in sim.liquid.sources.emitters)
    arrays = device_arrays(sim)
    total = sum(b for _, b in arrays.values())
    per = total / n
    top = sorted(arrays.values(), key=lambda t: -t[1])[:5]
    print(f"\n{shot}: {n} liquid particles, {total / 2**20:.1f} MiB of arrays, {per:.0f} B/particle; "
          + ", ".join(f"{p} {b / 2**20:.1f} MiB" for p, b in top))
    assert n == 74088 if shot == "fig1_full" else n == 278 * 1460  # 405,880
    # the neighbour lists are sized by the configured widths, not more
    L = sim.liquid
    assert L.fluid_neighbors.list.capacity == 4 * L.capacity * L.params.max_fluid_neighbors
    assert per <= ARRAY_BUDGET
