"""fig1_full's impact at full size, on a GPU: the known kick of the cloth (a defect, held here
until it is fixed; docs/wet_cloth.md "Limits", docs/performance.md "Nineteenth session"). Only
the bound on the cloth's speed is the expected failure (`raises=AssertionError`); a scene that
no longer lands at 3 m/s, a blow-up or any other error fails the test.

74 kg of water lands flat at 3 m/s on the 0.29 kg cloth. A cloth pushed by the liquid should
move at about the liquid's speed; measured on the CPU (5e3808f), the nodes under the block
reach 28 m/s within frame 10: the added mass's share (A3) hands the momentum DFSPH took from
the whole column to the thin attached layer. A small block on the hammock of
tests/test_coupling_impact.py shows only a 2x kick, so this needs the full size: ~45 s per frame
on the CPU, well under a second on a GPU. Skipped on the CPU (CI).

With coupling.compliant_pores ((A6) of solver/coupling/added_mass.py: the cloth yields inside
the DFSPH pressure iterations; the default since the twentieth session) the kick is less than
half (12.7 m/s on the CPU at 20 substeps), held here to 5x the landing speed and 0.6x the rigid
pores' kick; 2x (the expected failure's bound) is still not met. At fig1_full's 16 substeps (its config since the twenty-first
session) the CPU measures 9.13 m/s with the compliant pores (3.03x the 3.01 m/s landing) and
21.9 m/s with rigid pores; 13.2 and 27.9 m/s at 20 substeps on an H100."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import warp as wp

from coupling_stubs import DEVICE
from wick.pipeline.config import load_config
from wick.pipeline.scene_builder import build_scene
from wick.solver.simulation import Simulation

pytestmark = pytest.mark.skipif(DEVICE == "cpu", reason="fig1_full at full size: about 45 s per frame on the CPU")

FIG1 = Path(__file__).resolve().parents[1] / "configs" / "shots" / "fig1_full.yaml"


@wp.kernel
def _speed_max(v: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.float32)):
    i = wp.tid()
    wp.atomic_max(out, 0, wp.length(v[i]))


_RUNS = {}


def _fastest_cloth_node(sets=()) -> tuple[float, float]:
    """(fastest cloth node over frames 10-12, the block's landing speed) [m/s], one run per
    `sets` for the tests of this module."""
    key = tuple(sets)
    if key not in _RUNS:
        _RUNS[key] = _run(list(sets))
    return _RUNS[key]


def _run(sets):
    sim = Simulation(build_scene(load_config(str(FIG1), sets)), DEVICE)
    sim.prime()
    for _ in range(9):  # the fall: the block touches the cloth in frame 10
        sim.step_frame()
    n = sim.liquid.active_count()
    landing = float(np.linalg.norm(sim.liquid.v.numpy()[:n], axis=1).max())
    if not 2.5 < landing < 3.5:  # the free fall's 3.0 m/s (not the expected failure: a real one)
        raise RuntimeError(f"the block lands at {landing:.2f} m/s, not at the free fall's 3.0 m/s: the scene changed")
    cloth_max = wp.zeros(1, dtype=wp.float32, device=sim.device)
    sim.substep_hooks.append(lambda: wp.launch(_speed_max, dim=sim.cloth.x.shape[0], inputs=[sim.cloth.v, cloth_max],
                                               device=sim.device))
    for _ in range(3):  # frames 10-12: the impact
        sim.step_frame()
    print(f"fig1_full {sets or 'default'}: landing {landing:.2f} m/s, fastest cloth node {float(cloth_max.numpy()[0]):.2f} m/s")
    return float(cloth_max.numpy()[0]), landing


@pytest.mark.xfail(strict=True, raises=AssertionError,
                   reason="known defect: the cloth is kicked at the impact (27.9 m/s with the pores a rigid wall "
                   "within the liquid step, 13.2 m/s with the compliant pores, the default, on an H100 at 20 "
                   "substeps; 21.9 and 9.13 m/s at 16 substeps on the CPU, 3.03x the landing); the rest of "
                   "the kick comes from (A3)'s share on top of the yield the layer already followed, and CCD pass 1's "
                   "hits (docs/wet_cloth.md, Limits)")
def test_fig1_full_cloth_is_not_kicked_past_twice_the_landing_speed():
    """The defect's bound: a cloth pushed by the liquid moves at about the liquid's speed, so
    twice the landing speed at most. (It was 3x until the twenty-first session; at 16 substeps
    the CPU measures 3.03x, too close to that bound to tell a fix from run-to-run spread.)"""
    fastest, landing = _fastest_cloth_node()
    assert fastest <= 2.0 * landing, f"the cloth's fastest node {fastest:.2f} m/s, the liquid landed at {landing:.2f} m/s"


def test_fig1_full_compliant_pores_halve_the_kick():
    """The default (coupling.compliant_pores) within 5x the landing speed; the pores as a rigid
    wall within the liquid step reach 9.3x (27.9 m/s, CPU and H200)."""
    fastest, landing = _fastest_cloth_node()
    assert fastest <= 5.0 * landing, f"the cloth's fastest node {fastest:.2f} m/s, the liquid landed at {landing:.2f} m/s"
    rigid, _ = _fastest_cloth_node(["coupling.compliant_pores=false"])
    assert fastest <= 0.6 * rigid, (fastest, rigid)


def test_fig1_full_concurrent_cloth_with_compliant_pores_halves_the_kick():
    """coupling.concurrent_cloth with the compliant pores (since the twenty-first session (A6)
    applies there too): within 5x the landing speed, and at most 0.6x the kick of the concurrent
    cloth with the pores a rigid wall within the liquid step (its physics before)."""
    fastest, landing = _fastest_cloth_node(["coupling.concurrent_cloth=true"])
    assert fastest <= 5.0 * landing, f"the cloth's fastest node {fastest:.2f} m/s, the liquid landed at {landing:.2f} m/s"
    rigid, _ = _fastest_cloth_node(["coupling.concurrent_cloth=true", "coupling.compliant_pores=false"])
    assert fastest <= 0.6 * rigid, (fastest, rigid)
