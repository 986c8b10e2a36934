"""The diffusion's pore pair lists (coupling.pore_pair_lists, porous_moonkim.build_pore_pairs):
Verlet lists of the pores within h (1 + skin), each pore's partners ascending. The listed
demand and exchange kernels must give the grid walk's sums: to float64 round-off with the
lists (another order of the same terms), bit for bit where a list overflowed (the pore walks
the grid), and still after the pores moved by less than half the skin (the lists are a
superset of the pairs within h). A pore that moved farther makes the lists stale."""

from __future__ import annotations

import numpy as np
import warp as wp

from coupling_stubs import DEVICE
from wick.solver.coupling import porous_moonkim as pm
from wick.solver.neighbors import UniformGrid

H = 0.02
SKIN = 0.25
P = 600


def _pores(seed=3):
    rng = np.random.default_rng(seed)
    # a crumpled sheet: two layers 1 cm apart, pores 7 mm apart with jitter
    u, v = np.meshgrid(np.arange(15) * 0.007, np.arange(20) * 0.007)
    base = np.stack([u.ravel(), np.zeros(u.size), v.ravel()], 1)
    x = np.concatenate([base, base + [0.0035, 0.01, 0.0035]])[:P]
    x = x + rng.normal(0.0, 0.001, x.shape)
    sat = rng.uniform(0.0, 1.2, P).astype(np.float32)
    vol = np.full(P, 1.0e-7, np.float32)
    mass = rng.uniform(0.0, 1.0e-5, P)
    return x.astype(np.float32), sat, vol, mass


def _arrays(x, sat, vol, mass):
    d = DEVICE
    a = dict(x=wp.array(x, dtype=wp.vec3, device=d), sat=wp.array(sat, dtype=wp.float32, device=d),
             vol=wp.array(vol, dtype=wp.float32, device=d), mass=wp.array(mass, dtype=wp.float64, device=d))
    nodes = np.stack([np.arange(P), (np.arange(P) + 1) % P, (np.arange(P) + 7) % P], 1).astype(np.int32)
    a["nodes"] = wp.array(nodes, dtype=wp.vec3i, device=d)
    a["wd"] = wp.array(np.full((P, 3), 1.0 / 3.0), dtype=wp.vec3d, device=d)
    a["snap"] = wp.array(np.linspace(1.0e-6, 2.0e-6, P), dtype=wp.float64, device=d)
    a["wsum"] = wp.array(np.full(P, 1.0), dtype=wp.float64, device=d)
    a["count"] = wp.array([P], dtype=wp.int32, device=d)
    return a


def _grid(a):
    g = UniformGrid(P, 0.5 * (4.0 * 0.005 * 2 ** (1 / 3) + H), device=DEVICE, dilate=True)
    g.build(a["x"], a["count"])
    return g


def _lists(a, g, cap):
    d = DEVICE
    radius = H * (1.0 + SKIN)
    out = dict(count=wp.zeros(P, dtype=wp.int32, device=d), pairs=wp.zeros(P * cap, dtype=wp.int32, device=d),
               ref=wp.zeros(P, dtype=wp.vec3, device=d), need=wp.ones(1, dtype=wp.int32, device=d),
               builds=wp.zeros(1, dtype=wp.int32, device=d), overflow=wp.zeros(1, dtype=wp.int32, device=d))
    reach = int(np.ceil(radius / g.cell_size - 1e-6))
    wp.launch(pm.build_pore_pairs, dim=P, device=d,
              inputs=[a["x"], g.view, radius, reach, cap, P, out["need"]],
              outputs=[out["count"], out["pairs"], out["ref"], out["overflow"]])
    wp.launch(pm.pore_pairs_built, dim=1, device=d, inputs=[out["need"], out["builds"]])
    return out


GDIR = wp.vec3(0.0, -1.0, 0.0)
ON = wp.ones(1, dtype=wp.int32, device=DEVICE)
ARGS = (H, 0.1, 0.01, GDIR, 1.0e-3, ON)  # h, k_d, eta_d, gravity direction, dt, active (diffusion_interval)


def _walk(a, g):
    d = DEVICE
    dem = wp.zeros(P, dtype=wp.float64, device=d)
    wp.launch(pm.diffusion_demand, dim=P, device=d,
              inputs=[a["x"], a["sat"], a["vol"], a["mass"], g.view, *ARGS], outputs=[dem])
    nm = wp.zeros(P, dtype=wp.float64, device=d)
    wp.launch(pm.diffusion_exchange, dim=P, device=d,
              inputs=[a["x"], a["sat"], a["vol"], a["mass"], dem, g.view, a["nodes"], a["wd"], a["snap"], a["wsum"],
                      *ARGS], outputs=[nm])
    return dem.numpy(), nm.numpy()


def _listed(a, g, L, cap):
    d = DEVICE
    dem = wp.zeros(P, dtype=wp.float64, device=d)
    wp.launch(pm.diffusion_demand_listed, dim=P, device=d,
              inputs=[a["x"], a["sat"], a["vol"], a["mass"], g.view, L["count"], L["pairs"], P, cap, *ARGS],
              outputs=[dem])
    nm = wp.zeros(P, dtype=wp.float64, device=d)
    wp.launch(pm.diffusion_exchange_listed, dim=P, device=d,
              inputs=[a["x"], a["sat"], a["vol"], a["mass"], dem, g.view, L["count"], L["pairs"], P, cap,
                      a["nodes"], a["wd"], a["snap"], a["wsum"], *ARGS], outputs=[nm])
    return dem.numpy(), nm.numpy()


def test_lists_hold_every_pair_within_the_radius_in_ascending_order():
    x, sat, vol, mass = _pores()
    a = _arrays(x, sat, vol, mass)
    g = _grid(a)
    cap = 128
    L = _lists(a, g, cap)
    cnt = L["count"].numpy()
    pairs = L["pairs"].numpy().reshape(cap, P).T
    r = np.linalg.norm(x[:, None, :].astype(np.float64) - x[None, :, :], axis=2)
    for p in range(P):
        want = np.flatnonzero((r[p] < H * (1 + SKIN)) & (np.arange(P) != p))
        assert cnt[p] == len(want)
        np.testing.assert_array_equal(pairs[p, :cnt[p]], want)  # brute force, ascending
    assert cnt.max() > 20 and int(L["overflow"].numpy()[0]) == 0
    assert int(L["builds"].numpy()[0]) == 1 and int(L["need"].numpy()[0]) == 0


def test_listed_diffusion_is_the_grid_walk():
    x, sat, vol, mass = _pores()
    a = _arrays(x, sat, vol, mass)
    g = _grid(a)
    dw, nw = _walk(a, g)
    assert np.count_nonzero(dw) > P // 2 and np.abs(nw).max() > 0.0  # real exchanges
    L = _lists(a, g, 128)
    dl, nl = _listed(a, g, L, 128)
    np.testing.assert_allclose(dl, dw, rtol=1e-13, atol=1e-300)  # the same terms, ascending order
    np.testing.assert_allclose(nl, nw, rtol=1e-12, atol=1e-22)
    # lists too short for every pore: each walks the grid, bit for bit
    L4 = _lists(a, g, 4)
    assert int(L4["overflow"].numpy()[0]) > 4
    d4, n4 = _listed(a, g, L4, 4)
    np.testing.assert_array_equal(d4, dw)
    np.testing.assert_array_equal(n4, nw)


def test_lists_stay_valid_within_half_the_skin_and_go_stale_past_it():
    x, sat, vol, mass = _pores()
    a = _arrays(x, sat, vol, mass)
    g = _grid(a)
    L = _lists(a, g, 128)
    rng = np.random.default_rng(5)
    half = 0.5 * SKIN * H
    step = rng.normal(size=x.shape)
    step *= (0.99 * half * rng.uniform(0, 1, (P, 1))) / np.linalg.norm(step, axis=1, keepdims=True)
    moved = (x + step).astype(np.float32)
    b = _arrays(moved, sat, vol, mass)
    gb = _grid(b)
    need = wp.zeros(1, dtype=wp.int32, device=DEVICE)
    wp.launch(pm.pore_pairs_check, dim=P, device=DEVICE, inputs=[b["x"], L["ref"], half * half], outputs=[need])
    assert int(need.numpy()[0]) == 0
    dw, nw = _walk(b, gb)
    dl, nl = _listed(b, gb, L, 128)  # the old lists at the new positions
    np.testing.assert_allclose(dl, dw, rtol=1e-13, atol=1e-300)
    np.testing.assert_allclose(nl, nw, rtol=1e-12, atol=1e-22)
    far = moved.copy()
    far[17] = x[17] + np.float32([1.01 * half, 0.0, 0.0])  # (from where it was listed)
    c = _arrays(far, sat, vol, mass)
    wp.launch(pm.pore_pairs_check, dim=P, device=DEVICE, inputs=[c["x"], L["ref"], half * half], outputs=[need])
    assert int(need.numpy()[0]) == 1


def test_impact_with_pair_lists_is_the_walked_impact_and_resumes_bitwise():
    """The ball on the damp hammock (test_coupling_impact) with the pore pair lists: the same
    wetness as with the grid walks (to round-off), the mass ledger closed, the lists rebuilt
    now and then but not every substep; and a run restored from its state after frame 2
    repeats the continuous one bit for bit (the lists are rebuilt at the load and sum in
    ascending order)."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from test_coupling_impact import _scene
    from wick.io.sampling import prepare_scene
    from wick.solver.simulation import Simulation

    out = {}
    for on in (False, True):
        sc = _scene()
        sc.coupling.pore_pair_lists = on
        sim = Simulation(prepare_scene(sc), DEVICE)
        for f in range(4):
            sim.step_frame()
            if on and f == 1:
                saved = sim.state_dict()
        out[on] = (sim.coupler.node_mass.numpy().copy(), sim.ledger(), sim.coupler.pair_stats(), sim.cloth.x.numpy())
    (m0, l0, s0, x0), (m1, l1, s1, x1) = out[False], out[True]
    assert s0 == {} and 0 < s1["pore_pair_builds"] < 4 * 16 and s1["pore_pair_overflow"] == 0
    assert l1["absorbed"] > 1e-3 and abs(l1["error"]) < 1e-12 * l1["injected"]
    np.testing.assert_allclose(m1, m0, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(x1, x0, atol=1e-7)
    sc = _scene()
    sc.coupling.pore_pair_lists = True
    sim = Simulation(prepare_scene(sc), DEVICE)
    sim.load_state_dict(saved)
    for _ in range(2):
        sim.step_frame()
    np.testing.assert_array_equal(sim.coupler.node_mass.numpy(), m1)
    np.testing.assert_array_equal(sim.cloth.x.numpy(), x1)
