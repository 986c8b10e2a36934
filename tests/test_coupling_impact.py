"""Issue 4 (items 1, 7, 10): a heavy ball of water dropped on a light corner-pinned hammock, the
demo shot at a small size. Without stabilisation the partitioned coupling explodes (the 13 g
cloth is kicked by the reaction of 0.27 kg of water); with the added mass (solver/coupling/
added_mass.py) the cloth catches the ball, soaks it up, the wet patch spreads and drips fall.

The run (one shot, shared by the tests of this module) records, every frame: the highest and the
fastest liquid particle, the largest cloth edge stretch, saturations, the ledger.
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from coupling_stubs import DEVICE, grid_cloth
from wick.io.sampling import prepare_scene
from wick.solver.simulation import Simulation
from wick.solver.spec import ClothMaterial, ClothSpec, ColliderSpec, SceneSpec, SphereSource

FRAMES = 36
SIZE = 0.36
QUADS = 14
Y_CLOTH = 0.3
BALL_R = 0.04
BALL_Y = 0.37  # bottom of the ball 3 cm above the hammock
START = 0.2  # s: the hammock hangs still before the ball appears
S0 = 0.6  # a damp hammock: the impact over-saturates it within the short run, so it drips


def _scene(added_mass: bool = True) -> SceneSpec:
    v, t = grid_cloth(QUADS, QUADS, SIZE / QUADS, origin=(-SIZE / 2, Y_CLOTH, -SIZE / 2))
    h = SIZE / 2
    pins = np.asarray([i for i in range(len(v)) if abs(abs(v[i, 0]) - h) < 1e-6 and abs(abs(v[i, 2]) - h) < 1e-6],
                      np.int32)
    scene = SceneSpec(substeps=16)
    scene.coupling.added_mass = added_mass
    scene.liquid.particle_radius = 0.006
    scene.liquid.capacity = 4000
    scene.liquid.domain_min = (-1.0, -0.2, -1.0)
    scene.liquid.domain_max = (1.0, 1.5, 1.0)
    scene.porous.k_a = 1.0
    scene.porous.k_d = 0.02  # slow spreading: the centre over-saturates and drips within the short run
    scene.sources = [SphereSource(center=(0.0, BALL_Y, 0.0), radius=BALL_R, start_time=START)]
    scene.colliders = [ColliderSpec(name="floor", kind="plane", center=(0.0, 0.0, 0.0), normal=(0.0, 1.0, 0.0),
                                    size=2.4)]
    mat = ClothMaterial(areal_density=0.1, stretch_stiffness=1.0e3, damping=3.0, thickness=0.003, porosity=0.08)
    scene.cloths = [ClothSpec(name="hammock", vertices=v, triangles=t, pin_indices=pins, material=mat,
                              initial_saturation=S0)]
    return scene


def _run(scene: SceneSpec, frames: int):
    sim = Simulation(prepare_scene(scene), DEVICE)
    sim.prime()
    cl, lq = sim.cloth, sim.liquid
    e = cl.edges
    x0 = cl.x.numpy()
    L0 = np.linalg.norm(x0[e[:, 0]] - x0[e[:, 1]], axis=1)
    rows = []
    for _ in range(frames):
        sim.step_frame()  # raises if the ledger drifts beyond 1e-5
        n = lq.active_count()
        x = lq.x.numpy()[:n]
        v = lq.v.numpy()[:n]
        cx = cl.x.numpy()
        s = cl.node_saturation.numpy()
        led = sim.ledger()
        drip = lq.drip_age.numpy()[:n] >= 0.0 if n else np.zeros(0, bool)
        rows.append(dict(
            n=n, ymax=float(x[:, 1].max()) if n else -1.0, ymin=float(x[:, 1].min()) if n else 9.0,
            vmax=float(np.linalg.norm(v, axis=1).max()) if n else 0.0,
            stretch=float((np.linalg.norm(cx[e[:, 0]] - cx[e[:, 1]], axis=1) / L0).max()),
            cloth_centre=float(np.median(cx[:, 1])), cloth_low=float(cx[:, 1].min()), wet=int((s > S0 + 0.05).sum()), smax=float(s.max()),
            drips_below=int((x[drip, 1] < cx[:, 1].min()).sum()) if n else 0,
            mass_on_cloth=float(lq.mass.numpy()[:n][x[:, 1] > 0.05].sum()) if n else 0.0,
            mass_near=float(lq.mass.numpy()[:n][np.linalg.norm(x[:, [0, 2]], axis=1) < 2 * SIZE].sum()) if n else 0.0,
            **led))
    return sim, rows


_SHOTS = {}


def _shot(concurrent) -> dict:
    """The impact shot, in the serial order (False; the compliant pores on, the default), with
    the concurrent cloth (True) or in the serial order with the pores a rigid wall within the
    liquid step ("rigid", coupling.compliant_pores off), run once each."""
    if concurrent not in _SHOTS:
        scene = _scene()
        scene.coupling.concurrent_cloth = concurrent is True
        scene.coupling.compliant_pores = concurrent != "rigid"
        sim, rows = _run(scene, FRAMES)
        born = next(i for i, r in enumerate(rows) if r["n"] > 0)
        contact = next(i for i, r in enumerate(rows) if r["n"] > 0 and r["ymin"] < r["cloth_centre"] + 0.03)
        impact_speed = rows[contact - 1]["vmax"]  # the falling ball, the frame before it touches
        _SHOTS[concurrent] = dict(sim=sim, rows=rows, born=born, contact=contact, impact_speed=impact_speed,
                                  top0=BALL_Y + BALL_R + 0.006)
    return _SHOTS[concurrent]


@pytest.fixture(scope="module", params=[False, True, "rigid"], ids=["serial", "concurrent-cloth", "rigid-pores"])
def shot(request):
    """Every physics test of the shot runs for both orders of the substep: the serial one
    (the cloth after the liquid) and coupling.concurrent_cloth (the cloth beside the liquid,
    with the liquid's forces of the previous substep), and for the serial order with the
    pores a rigid wall within the liquid step (coupling.compliant_pores off; on by default:
    the cloth yields inside the pressure solve)."""
    return _shot(request.param)


@pytest.fixture(scope="module")
def dry_rows():
    scene = _scene()
    scene.sources = []
    scene.liquid.capacity = 16
    return _run(scene, 24)[1]


CPU_ONLY = pytest.mark.skipif(DEVICE != "cpu", reason="a bitwise comparison of two runs: on a GPU float atomics "
                              "add in another order each run (tests/test_gpu_switches.py covers the GPU walks)")
"""The bitwise comparisons of this file run on the CPU only (WICK_TEST_DEVICE=cpu, as in CI)."""


def test_no_liquid_is_thrown_above_the_ball(shot):
    assert max(r["ymax"] for r in shot["rows"]) <= shot["top0"] + 0.05


def test_impact_is_not_violent(shot):
    """The fastest liquid after contact: at most 3x the impact speed, the splash the same ball
    makes on a rigid floor with this DFSPH (2.3-2.8x); the unstabilised coupling reaches 5-9x.
    The same bound holds for the concurrent cloth (with its predictor, added_mass.py (A5))."""
    rows, c = shot["rows"], shot["contact"]
    v_imp = shot["impact_speed"]
    assert 0.5 < v_imp < 2.0
    # (the concurrent cloth without its predictor (A5) reached 3.4x here: the cloth yielded one
    # substep late, so the liquid met a stiffer sheet in the substep of contact; with it 2.5x)
    assert max(r["vmax"] for r in rows[c:c + 6]) <= 3.0 * v_imp


def test_cloth_stays_within_its_stretch_limit(shot):
    lim = shot["sim"].scene.cloths[0].material.stretch_limit
    assert max(r["stretch"] for r in shot["rows"]) <= 1.15 * lim


def test_the_hammock_catches_the_liquid(shot):
    """Nothing is sprayed away: the liquid stays on or in the cloth, or drips and runs down
    to the floor under it (within twice the hammock's size of its centre)."""
    rows = shot["rows"]
    last = rows[-1]
    assert last["killed"] < 0.02 * last["injected"]  # nothing left the domain
    assert last["absorbed"] + last["mass_near"] > 0.95 * last["injected"]
    assert last["absorbed"] > 0.3 * last["injected"]  # a good part soaked up
    # until the cloth is soaked, it holds the ball
    c = shot["contact"]
    assert rows[c + 6]["absorbed"] + rows[c + 6]["mass_on_cloth"] > 0.8 * last["injected"]


def test_absorption_spreading_and_dripping(shot):
    rows, c = shot["rows"], shot["contact"]
    assert max(r["smax"] for r in rows) > 0.9  # soaked under the impact
    early, late = rows[c + 2]["wet"], rows[-1]["wet"]
    assert late > 1.5 * early  # the wet patch spreads
    # over-saturated nodes give their excess out (seed 2.6): hanging drops grow under the cloth
    # (the demo shot, tests/test_demo_shot.py, runs long enough to see them fall as drips)
    cp = shot["sim"].coupler
    assert rows[-1]["smax"] >= 1.0 - 1e-3
    assert float(cp._stats.numpy()[1]) > 0.0
    assert float(cp.pore_pending.numpy().sum()) + max(r["in_flight"] for r in rows) > 0.0


def test_wet_cloth_sags_more_than_dry(shot, dry_rows):
    """The same hammock without the ball (dry) hangs higher than the soaked one at the end."""
    dry = np.mean([Y_CLOTH - r["cloth_low"] for r in dry_rows[-6:]])
    wet = np.mean([Y_CLOTH - r["cloth_low"] for r in shot["rows"][-6:]])
    assert wet > dry + 0.01, (wet, dry)


def test_concurrent_cloth_is_the_serial_shot_one_substep_late():
    """coupling.concurrent_cloth changes one thing: the cloth takes the liquid's forces one
    substep (2.1 ms) late, corrected by the predictor (A5), and the liquid attached at the start
    of the substep. The shot stays the serial one's within a few millimetres and a few per
    cent, every frame, and the splash at impact is no faster (and the switch really arrived:
    not the same numbers; the predictor ran)."""
    a, b = _shot(False)["rows"], _shot(True)["rows"]
    sim = _shot(True)["sim"]
    assert sim.concurrent_cloth and not _shot(False)["sim"].concurrent_cloth
    assert sim.coupler.predict_liquid_force and np.abs(sim.coupler.node_force_predicted.numpy()).max() > 0.0
    assert sim.coupler.compliant_pores and sim.liquid.boundary_response is not None  # (A6) in both orders
    assert any(ra["cloth_low"] != rb["cloth_low"] for ra, rb in zip(a, b))
    # [m], of sags of 6-7 cm. On a GPU float atomics add in another order each run, so the two
    # shots are two samples of the impact, not one order against the other: their lowest nodes
    # differed by 6.85 mm on an H200 (5e3808f, nineteenth session), against < 6 mm on the CPU.
    sag_tol = 6e-3 if DEVICE == "cpu" else 1.0e-2
    for ra, rb in zip(a, b):
        # (on a GPU: which particle falls below the removal mass first, and when, may differ by a few)
        assert abs(ra["n"] - rb["n"]) <= (0 if DEVICE == "cpu" else max(3, ra["n"] // 50)), (ra["n"], rb["n"])
        assert abs(ra["cloth_low"] - rb["cloth_low"]) < sag_tol, (ra["cloth_low"], rb["cloth_low"])
        assert abs(ra["cloth_centre"] - rb["cloth_centre"]) < sag_tol, (ra["cloth_centre"], rb["cloth_centre"])
        assert abs(ra["absorbed"] - rb["absorbed"]) <= 0.02 * ra["injected"], (ra["absorbed"], rb["absorbed"])
        assert rb["error"] < 1e-5
    c = _shot(False)["contact"]
    va, vb = max(r["vmax"] for r in a[c:c + 6]), max(r["vmax"] for r in b[c:c + 6])
    assert vb <= 1.05 * va, (vb, va)


def test_compliant_pores_yield_inside_the_pressure_solve():
    """coupling.compliant_pores (the default) reached the liquid (its pressure iterations
    rewrite the pores' boundary velocities), and the shot is the one with the pores a rigid wall
    within the liquid step within a centimetre of sag and a few per cent of absorbed mass,
    every frame, with a splash no faster."""
    a, b = _shot("rigid")["rows"], _shot(False)["rows"]
    sim = _shot(False)["sim"]
    assert sim.coupler.compliant_pores and not _shot("rigid")["sim"].coupler.compliant_pores
    assert sim.liquid.boundary_response is not None and _shot("rigid")["sim"].liquid.boundary_response is None
    assert any(ra["cloth_low"] != rb["cloth_low"] for ra, rb in zip(a, b))
    for ra, rb in zip(a, b):
        assert abs(ra["cloth_low"] - rb["cloth_low"]) < 1.0e-2, (ra["cloth_low"], rb["cloth_low"])
        assert abs(ra["absorbed"] - rb["absorbed"]) <= 0.03 * ra["injected"], (ra["absorbed"], rb["absorbed"])
        assert rb["error"] < 1e-5
    c = _shot("rigid")["contact"]
    va, vb = max(r["vmax"] for r in a[c:c + 6]), max(r["vmax"] for r in b[c:c + 6])
    assert vb <= 1.05 * va, (vb, va)


@CPU_ONLY
@pytest.mark.parametrize("concurrent", [False, True, "rigid"], ids=["serial", "concurrent-cloth", "rigid-pores"])
def test_shot_resumes_bitwise(concurrent):
    """A state saved between frames holds what crosses into the next substep: the CCD's
    momentum waiting for the cloth's next step (cloth.external_force; zero in this shot at the
    save, where no particle hits the cloth), and with the concurrent cloth the liquid's last
    forces on the pores (not zero: the ball lies on the hammock). Loaded into a new simulation
    it continues bitwise as the run that did not stop."""
    scene = _scene()
    scene.coupling.concurrent_cloth = concurrent is True
    scene.coupling.compliant_pores = concurrent != "rigid"
    sim = Simulation(prepare_scene(scene), DEVICE)
    sim.prime()
    for _ in range(9):
        sim.step_frame()
    saved = sim.state_dict()
    assert ("coupler.pore_force" in saved) is (concurrent is True)
    assert ("coupler.pore_added_mass" in saved) is (concurrent != "rigid")  # (A6) reads the last (A2) (serial order)
    if concurrent is True:
        assert np.abs(saved["coupler.pore_force"]).max() > 0.0  # the ball presses on the hammock
    for _ in range(3):
        sim.step_frame()
    other = Simulation(prepare_scene(scene), DEVICE)
    other.prime()
    other.load_state_dict(saved)
    for _ in range(3):
        other.step_frame()
    n = sim.liquid.active_count()
    assert other.liquid.active_count() == n > 100
    np.testing.assert_array_equal(sim.liquid.x.numpy()[:n], other.liquid.x.numpy()[:n])
    np.testing.assert_array_equal(sim.cloth.x.numpy(), other.cloth.x.numpy())
    np.testing.assert_array_equal(sim.coupler.node_mass.numpy(), other.coupler.node_mass.numpy())


@CPU_ONLY
@pytest.mark.parametrize("interval", [1, 4])
def test_concurrent_diffusion_gives_the_serial_frames_bitwise(interval):
    """porous.concurrent_diffusion moves each substep's diffusion (eqs 8-9) and the wet weight
    it gives the cloth to the start of the next substep (beside the pore placement, the liquid
    step and CCD pass 1, which read none of it), and a frame's last one to the frame's end: every
    frame is bitwise the serial one, with the diffusion every substep or every 4th, through a
    save and load of the state."""
    out = []
    for concurrent in (False, True):
        scene = _scene()
        scene.porous.concurrent_diffusion = concurrent
        scene.porous.diffusion_interval = interval
        sim = Simulation(prepare_scene(scene), DEVICE)
        assert sim.coupler.concurrent_diffusion is concurrent
        runs = []
        deferred = sim.coupler._deferred_diffusion
        sim.coupler._deferred_diffusion = lambda: (runs.append(1), deferred())
        sim.prime()
        frames = []
        for k in range(12):
            sim.step_frame()
            if k == 7:
                saved = sim.state_dict()
            if k == 9:
                sim.load_state_dict(saved)
            frames.append((sim.coupler.node_mass.numpy().copy(), sim.cloth.node_saturation.numpy().copy(),
                           sim.cloth.x.numpy().copy(), sim.liquid.x.numpy()[:sim.liquid.active_count()].copy()))
        out.append(frames)
        # deferred: at the start of each substep and at each frame's end; serial: never
        assert len(runs) == (12 * (scene.substeps + 1) if concurrent else 0)
    assert out[0][-1][3].shape[0] > 100  # the ball is there
    assert np.abs(out[0][-1][0] - out[0][4][0]).max() > 0.0  # and the node masses moved
    for fa, fb in zip(*out):
        for a, b in zip(fa, fb):
            np.testing.assert_array_equal(a, b)


@CPU_ONLY
def test_overlapped_cloth_prep_gives_the_serial_frames_bitwise(monkeypatch):
    """coupling.overlap_cloth_prep: the wet bonds' search and CCD pass 1's mesh made at the
    start of the substep (beside the liquid step on a GPU), CCD pass 2's mesh before (A3)'s
    share (beside it), CCD pass 1 after the liquid step in the last part: the substep as the
    parts of Simulation._beside_liquid_parts, run in turn here (the CPU has no second stream),
    is bitwise the serial substep, through the impact (CCD hits) and the wet bonds. With the
    side streams, the attachment and (A3)'s share walk a pore grid of their own (sorted in the
    first part), and porous_step sorts the moved pores into the porous stages' grid before the
    share (beside it on a GPU). coupling.side_after_lists: the same with the side part after the
    liquid's lists (the parts lists, side, solves, post)."""
    import wick.solver.coupling.coupler as coupler_mod

    monkeypatch.setattr(coupler_mod, "run_beside", lambda side, device, work: (work(), coupler_mod.no_join)[1])
    FR = 18
    out = []
    for parts in (False, True, "after lists"):
        if parts:  # (objects stand for the side streams; run_beside runs the work at once)
            monkeypatch.setattr(coupler_mod, "side_stream", lambda device, enabled: object() if enabled else None)
        sc = _scene()
        sc.coupling.side_after_lists = parts == "after lists"  # (lists, side, solves, post)
        sim = Simulation(prepare_scene(sc), DEVICE)
        if parts == "after lists":
            assert sim._beside_liquid_parts(sim.scene.frame_dt / sim.scene.substeps)[0] is not None
        co = sim.coupler
        assert co.overlap_prep
        assert (co._prep_stream is not None) == bool(parts)  # (no stream on the CPU: in place)
        assert (co.attach_grid is not co.pore_grid) == bool(parts)
        calls = []
        prep = sim.cloth.prepare_step
        sim.cloth.prepare_step = lambda: (calls.append(1), prep())[1]
        builds = []
        for name, grid in (("attach", co.attach_grid), ("pores", co.pore_grid)):
            if name == "attach" and grid is co.pore_grid:
                continue  # (the serial substep's attachment walks pore_grid itself)
            b = grid.build
            grid.build = (lambda b, name: lambda *a: (builds.append(name), b(*a))[1])(b, name)
        if parts:

            def substep(dt, mark=None):
                for part in sim._beside_liquid_parts(dt):
                    if part is not None:
                        part()
            sim._device_substep = substep
        sim.prime()
        frames = []
        for _ in range(FR):
            sim.step_frame()
            frames.append((sim.cloth.x.numpy().copy(), sim.cloth.v.numpy().copy(), sim.coupler.node_mass.numpy().copy(),
                           sim.liquid.x.numpy()[:sim.liquid.active_count()].copy()))
        out.append((frames, int(co.ccd.hits.numpy()[0])))
        # the bond search once per substep in both: ahead of the cloth step in the parts, inside
        # it in the serial substep (the prepared step does not search again)
        steps = FR * sim.scene.substeps
        assert sum(calls) == steps
        # serial: one pore grid, sorted in porous_step and reused by the next attachment (built
        # again only in the first substep); parts: the attachment's own every substep, too
        assert builds.count("pores") == steps + (0 if parts else 1)
        assert builds.count("attach") == (steps if parts else 0)
    assert out[0][1] > 0  # the CCD stopped particles: its meshes mattered
    assert out[0][0][-1][3].shape[0] > 100
    for k in (1, 2):  # the side part beside the whole liquid step, and after its lists
        assert out[0][1] == out[k][1]
        for fa, fb in zip(out[0][0], out[k][0]):
            for a, b in zip(fa, fb):
                np.testing.assert_array_equal(a, b)


@CPU_ONLY
def test_concurrent_diffusion_with_the_concurrent_cloth_changes_nothing():
    """Both switches together: the diffusion is deferred into the concurrent cloth's first
    part (before the attachment), and every frame is bitwise that of the concurrent cloth
    alone."""
    out = []
    for diffusion in (False, True):
        scene = _scene()
        scene.coupling.concurrent_cloth = True
        scene.porous.concurrent_diffusion = diffusion
        sim = Simulation(prepare_scene(scene), DEVICE)
        sim.prime()
        for _ in range(11):
            sim.step_frame()
        out.append((sim.coupler.node_mass.numpy(), sim.cloth.x.numpy(),
                    sim.liquid.x.numpy()[:sim.liquid.active_count()]))
    assert out[0][2].shape[0] > 100
    for a, b in zip(*out):
        np.testing.assert_array_equal(a, b)


def test_concurrent_diffusion_refuses_pore_pair_lists():
    scene = _scene()
    scene.porous.concurrent_diffusion = True
    scene.coupling.pore_pair_lists = True
    with pytest.raises(ValueError, match="porous.concurrent_diffusion needs coupling.pore_pair_lists"):
        Simulation(prepare_scene(scene), DEVICE)


@CPU_ONLY
def test_reused_pore_grid_changes_nothing():
    """(A1) reuses the pore grid that porous_step built at the end of the last substep (the
    cloth does not move between substeps): the ball's impact on the damp hammock (attached
    liquid, absorption, drips) is bitwise the same with the rebuild (reuse_pore_grid off),
    through a load of an earlier state (the cloth jumps back: the grid must be rebuilt)."""
    out = []
    for reuse in (False, True):
        sim = Simulation(prepare_scene(_scene()), DEVICE)
        sim.prime()
        sim.coupler.reuse_pore_grid = reuse
        for k in range(14):
            sim.step_frame()
            if k == 8:
                saved = sim.state_dict()
            if k == 10:
                sim.load_state_dict(saved)
        out.append((sim.liquid.x.numpy()[:sim.liquid.active_count()], sim.cloth.x.numpy(),
                    sim.coupler.node_mass.numpy()))
    assert out[0][0].shape[0] > 100  # the ball is there
    for a, b in zip(*out):
        np.testing.assert_array_equal(a, b)


PORE_WALKS = {"pore_attached_mass_coop", "diffusion_demand_coop", "diffusion_exchange_coop", "pore_flow_coop",
              "pore_absorb_coop"}
LIQUID_WALKS = {"attach_liquid_coop", "share_motion_coop", "absorb_liquid_coop"}


@CPU_ONLY
def test_cooperative_walks_are_the_same_sums(monkeypatch):
    """coupling.cooperative_walks: attach, attached mass, share motion, pore flow, absorption (both
    steps) and the diffusion demand and exchange walk the 27 cells with a block of lanes per
    query and add the lanes' sums with wp.tile_sum. On the CPU a block is one lane, so the
    ball's impact on the damp hammock (attached liquid, absorption, diffusion, drips) is
    bitwise the same as with one thread per query, with every walk cooperative (true: the
    liquid walks over the particles near a pore only, neighbors.list_near) and with `auto`
    (all cooperative on a GPU, none on the CPU); and the cooperative kernels that each setting
    names are the ones that ran."""
    tiled = []
    launch_tiled = wp.launch_tiled

    def spy(kernel, *a, **kw):
        tiled.append(kernel.key)
        return launch_tiled(kernel, *a, **kw)

    monkeypatch.setattr(wp, "launch_tiled", spy)
    out = []
    for coop in (False, True, "auto"):
        tiled.clear()
        sc = _scene()
        sc.coupling.cooperative_walks = coop
        sc.coupling.pore_walk_lanes = 0  # (the tiled walks; the laned ones: below)
        sc.coupling.liquid_walk_lanes = 0
        sim = Simulation(prepare_scene(sc), DEVICE)
        sim.prime()
        c = sim.coupler
        on = coop is True or (coop == "auto" and wp.get_device(DEVICE).is_cuda)
        assert (c.coop_pores, c.coop_liquid) == (on, on)
        for _ in range(12):
            sim.step_frame()
        walks = set(tiled) & (PORE_WALKS | LIQUID_WALKS)
        assert walks == (PORE_WALKS | LIQUID_WALKS if on else set()), \
            (coop, sorted(walks))
        out.append((sim.liquid.x.numpy()[:sim.liquid.active_count()], sim.liquid.v.numpy()[:sim.liquid.active_count()],
                    sim.cloth.x.numpy(), sim.coupler.node_mass.numpy()))
        assert sim.ledger()["error"] < 1e-5
    assert out[0][0].shape[0] > 100  # the ball is there
    assert float(out[0][3].sum()) > 0.0  # the hammock took up liquid
    for other in out[1:]:
        for a, b in zip(out[0], other):
            np.testing.assert_array_equal(a, b)


def test_cooperative_walks_value_is_checked():
    sc = _scene()
    sc.coupling.cooperative_walks = "sometimes"
    with pytest.raises(ValueError, match="coupling.cooperative_walks"):
        Simulation(prepare_scene(sc), DEVICE)


@CPU_ONLY
def test_pore_walk_lanes_are_the_same_sums(monkeypatch):
    """coupling.pore_walk_lanes / liquid_walk_lanes: the five per-pore walks and the three walks
    over the listed liquid particles as *_laned kernels, lanes of a warp per item summed by warp
    shuffles (solver/lanes.py). On the CPU they run one lane per item, so the ball's impact on
    the damp hammock is bitwise what the tiled cooperative walks give, and the laned kernels are
    the ones that ran (instead of the tiled ones)."""
    ran = []
    launch = wp.launch

    def spy(kernel, *a, **kw):
        ran.append(kernel.key)
        return launch(kernel, *a, **kw)

    monkeypatch.setattr(wp, "launch", spy)
    laned = {"pore_attached_mass_laned", "pore_flow_laned", "pore_absorb_laned", "diffusion_demand_laned",
             "diffusion_exchange_laned", "attach_liquid_laned", "share_motion_laned", "absorb_liquid_laned"}
    out = []
    for lanes in (0, 8):
        ran.clear()
        sc = _scene()
        sc.coupling.cooperative_walks = True
        sc.coupling.pore_walk_lanes = lanes
        sc.coupling.liquid_walk_lanes = lanes
        sim = Simulation(prepare_scene(sc), DEVICE)
        sim.prime()
        assert sim.coupler.pore_walk_lanes == sim.coupler.liquid_walk_lanes == (1 if lanes else 0)
        for _ in range(12):
            sim.step_frame()
        assert (set(ran) & laned) == (laned if lanes else set())
        n = sim.liquid.active_count()
        out.append((sim.liquid.x.numpy()[:n], sim.liquid.v.numpy()[:n], sim.cloth.x.numpy(),
                    sim.coupler.node_mass.numpy()))
        assert sim.ledger()["error"] < 1e-5
    assert float(out[0][3].sum()) > 0.0
    for a, b in zip(out[0], out[1]):
        np.testing.assert_array_equal(a, b)
