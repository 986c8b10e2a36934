"""Wet cohesion (seed §III, model of its reference [6], Lin 2014): saturation-driven bonds
between cloth layers and between cloth and colliders, wet friction, no penetration traded."""

import numpy as np
import pytest

from wick.io.sampling import triangulate_collider
from wick.solver.cloth.solver import ClothSolver
from wick.solver.spec import AdhesionParams, ClothMaterial, ClothSpec, ColliderSpec, SceneSpec

from cloth_helpers import convex_inside, edge_triangle_intersections, grid

P_MAX = AdhesionParams().max_pressure
S_THR = AdhesionParams().saturation_threshold


def _phi(s):
    return float(np.clip((s - S_THR) / (1.0 - S_THR), 0.0, 1.0))


def _mesh_collider(**kw):
    c = ColliderSpec(**kw)
    c.vertices, c.triangles = triangulate_collider(c, 0.01)
    return c


# --------------------------------------------------------------------------------------
# two sheets pulled apart
# --------------------------------------------------------------------------------------
N_SHEET = 11
SIZE = 0.1  # two 10 cm sheets, the top one resting on the pinned bottom one (no gravity)
RATE = 100.0  # the pull on the top sheet grows at 100 Pa/s


def _stacked(sat):
    vb, t = grid(N_SHEET, SIZE, y=0.0)
    vt, _ = grid(N_SHEET, SIZE, y=0.002)  # one thickness apart: in contact
    n = N_SHEET * N_SHEET
    sc = SceneSpec(gravity=(0.0, 0.0, 0.0),
                   cloths=[ClothSpec("bottom", vb, t, pin_indices=np.arange(n, dtype=np.int32)),
                           ClothSpec("top", vt, t)])
    s = ClothSolver(sc, "cpu")
    s.node_saturation.assign(np.full(2 * n, sat, np.float32))
    area = 2.0 * s.adhesion.half_area.numpy()[n:]  # lumped vertex areas of the top sheet
    return s, sc, n, area


def _separation_pressure(sat):
    """Pull per area [Pa] at which the top sheet's mean gap passes the release distance."""
    s, sc, n, area = _stacked(sat)
    dt = sc.frame_dt / sc.substeps
    f = np.zeros((2 * n, 3), np.float32)
    for k in range(1, 400):
        P = RATE * k * dt
        f[n:, 1] = P * area
        s.external_force.assign(f)
        s.step(dt)
        if s.x.numpy()[n:, 1].mean() - 0.002 > sc.adhesion.release_distance:
            return P
    raise AssertionError("the sheets never came apart")


def test_pulling_wet_sheets_apart_takes_more_force_the_wetter_they_are(device):
    sats = (0.0, 0.3, 0.6, 1.0)
    P = [_separation_pressure(s) for s in sats]
    # dry: only the inertia of the 0.2 kg/m^2 sheet during the ramp (a few Pa), no adhesion
    assert P[0] < 0.1 * P_MAX
    assert all(b > a + 5.0 for a, b in zip(P, P[1:])), P
    # wet: the ramp value reaches phi(s) x max_pressure (A3) plus the same inertial delay
    for s, p in zip(sats[1:], P[1:]):
        assert p - P[0] == pytest.approx(_phi(s) * P_MAX, rel=0.05, abs=1.0), (s, p, P[0])


def test_held_sheets_report_the_adhesion_force_they_transmit(device):
    s, sc, n, area = _stacked(1.0)
    dt = sc.frame_dt / sc.substeps
    f = np.zeros((2 * n, 3), np.float32)
    f[n:, 1] = 20.0 * area  # 20 Pa < max_pressure: held
    for _ in range(48):
        s.external_force.assign(f)
        s.step(dt)
    x = s.x.numpy()
    assert np.abs(x[n:, 1] - 0.002).max() < 1e-4  # still in contact
    # the bonds pull the top sheet down with exactly the applied pull (contact_adhesion, eq. A5)
    adh = s.frame_state()["cloth_top_contact_adhesion"]
    np.testing.assert_allclose(adh.sum(), 20.0 * area.sum(), rtol=0.02)
    np.testing.assert_allclose(adh, 20.0 * area, rtol=0.1, atol=2e-5)
    assert s.adhesion.stats()["cloth_bonds"] == 2 * n  # every vertex of both layers bonded


# --------------------------------------------------------------------------------------
# friction and cloth-collider bonds
# --------------------------------------------------------------------------------------
def test_wet_friction_is_linear_in_saturation_and_dry_cloth_is_unchanged(device):
    R = 0.15
    ball = _mesh_collider(name="ball", kind="sphere", center=(0.0, 0.0, 0.0), radius=R)
    v, t = grid(9, 0.3, origin=(-0.15, -0.15), y=R + 0.004)
    mat = ClothMaterial(friction=0.3)
    on = SceneSpec(cloths=[ClothSpec("c", v, t, material=mat)], colliders=[ball],
                   adhesion=AdhesionParams(friction_wet=0.9))
    off = SceneSpec(cloths=[ClothSpec("c", v, t, material=mat)], colliders=[ball],
                    adhesion=AdhesionParams(enabled=False))
    a, b = ClothSolver(on, device), ClothSolver(off, device)
    dt = on.frame_dt / on.substeps
    for _ in range(48):
        a.step(dt)
        b.step(dt)
    # dry cloth: the wet model changes nothing, bit for bit (on a GPU, whose float atomics add
    # in another order each run, within what two runs of one setting differ by: 1.5e-5 m)
    if device == "cpu":
        np.testing.assert_array_equal(a.x.numpy(), b.x.numpy())
    else:
        np.testing.assert_allclose(a.x.numpy(), b.x.numpy(), rtol=0.0, atol=1e-4)
    assert np.all(a.contact_adhesion.numpy() == 0.0)
    # eq. A6: friction goes linearly from the material's 0.3 to 0.9, saturating at s = 1
    sat = np.linspace(0.0, 1.18, len(v)).astype(np.float32)
    a.node_saturation.assign(sat)
    a.step(dt)
    np.testing.assert_allclose(a.collisions.friction.numpy(), 0.3 + 0.6 * np.clip(sat, 0, 1), rtol=1e-6)


def _sphere_push(sat, push=1.5):
    R = 0.15
    ball = _mesh_collider(name="ball", kind="sphere", center=(0.0, 0.0, 0.0), radius=R)
    v, t = grid(11, 0.3, origin=(-0.15, -0.15), y=R + 0.004)
    sc = SceneSpec(cloths=[ClothSpec("c", v, t)], colliders=[ball])
    s = ClothSolver(sc, "cpu")
    n = len(v)
    s.node_saturation.assign(np.full(n, sat, np.float32))
    area = 2.0 * s.adhesion.half_area.numpy()
    dt = sc.frame_dt / sc.substeps
    for _ in range(96):  # 0.5 s: drape
        s.step(dt)
    x0 = s.x.numpy().copy()
    f = np.zeros((n, 3), np.float32)
    f[:, 0] = push * area  # a sideways push of 1.5 Pa (75 % of the sheet's weight)
    inside = 0
    for _ in range(96):  # 0.5 s of pushing
        s.external_force.assign(f)
        s.step(dt)
        inside += int(convex_inside(s.x.numpy(), ball.vertices, ball.triangles).sum())
    return s.x.numpy()[n // 2, 0] - x0[n // 2, 0], inside, s


def test_wet_sheet_on_a_sphere_slides_less_under_a_sideways_push(device):
    dry, inside_dry, _ = _sphere_push(0.0)
    wet, inside_wet, s = _sphere_push(1.0)
    assert dry > 0.1  # the dry sheet (friction 0.3) slides off the ball
    assert abs(wet) < 0.01 * dry  # the soaked one clings (friction 0.8 + adhesive load)
    assert inside_dry == 0 and inside_wet == 0
    assert s.adhesion.stats()["collider_bonds"] > 0.5 * len(s.x.numpy())


# --------------------------------------------------------------------------------------
# a towel folded onto itself, shaken
# --------------------------------------------------------------------------------------
def _folded_towel(nx=21, nz=11, L=0.2, W=0.1, gap=0.003):
    """Flat rest towel L x W; start positions folded in half at x = L/2 and hanging from the
    pinned edge x = 0 (in the solver's Y-down direction), layers gap apart along x."""
    xs, zs = np.linspace(0.0, L, nx), np.linspace(0.0, W, nz)
    X, Z = np.meshgrid(xs, zs, indexing="ij")
    v = np.stack([X.ravel(), np.zeros(X.size), Z.ravel()], 1).astype(np.float32)
    t = []
    for i in range(nx - 1):
        for j in range(nz - 1):
            a = i * nz + j
            b, c, d = a + 1, a + nz, a + nz + 1
            t += [(a, b, d), (a, d, c)] if (i + j) % 2 == 0 else [(a, b, c), (b, d, c)]
    t = np.asarray(t, np.int32)
    row = np.repeat(np.arange(nx), nz)
    mid = (nx - 1) // 2
    along = np.where(row > mid, L - v[:, 0], v[:, 0])  # distance from the pinned edge when folded
    off = np.where(row > mid, gap, np.where(row == mid, gap / 2, 0.0))
    folded = np.stack([off, -along, v[:, 2]], 1).astype(np.float32)
    return v, t, folded, row


def _shake_towel(sat, T=1.5):
    v, t, folded, row = _folded_towel()
    pins = np.nonzero(row == 0)[0].astype(np.int32)
    times = np.linspace(0.0, T, 241)
    # after 0.2 s, the pinned edge shakes across the layers: 2 cm at 4 Hz (peak 1.3 g)
    shake = np.where(times > 0.2, 0.02 * np.sin(2 * np.pi * 4.0 * (times - 0.2)), 0.0)
    targets = np.repeat(folded[pins][None], len(times), 0)
    targets[:, :, 0] += shake[:, None]
    sc = SceneSpec(cloths=[ClothSpec("towel", v, t, pin_indices=pins, pin_sample_times=times,
                                     pin_targets=targets.astype(np.float32))])
    s = ClothSolver(sc, "cpu")
    s.x.assign(folded)
    s.node_saturation.assign(np.full(len(v), sat, np.float32))
    dt = sc.frame_dt / sc.substeps
    free_edge = np.nonzero(row == row.max())[0]
    worst = 0
    for k in range(int(round(T / dt))):
        s.update_control((k + 1) * dt)
        s.step(dt)
        if k % 8 == 7:
            worst = max(worst, edge_triangle_intersections(s.x.numpy(), s.edges, t))
    x = s.x.numpy()
    # folded: the free edge lies on the pinned edge; unfolded: it hangs a towel length below
    return float(np.linalg.norm(x[free_edge] - x[pins], axis=1).mean()), worst, s


def test_soaked_towel_stays_folded_after_a_shake_that_unfolds_the_dry_one(device):
    dry, inter_dry, _ = _shake_towel(0.0)
    wet, inter_wet, s = _shake_towel(1.1)
    assert dry > 0.15  # unfolded: its free edge hangs ~20 cm below the pins
    assert wet < 0.02  # still folded
    assert inter_dry == 0 and inter_wet == 0
    assert s.adhesion.stats()["cloth_bonds"] > 150


# --------------------------------------------------------------------------------------
# adhesion at its maximum never trades penetration for stickiness
# --------------------------------------------------------------------------------------
MAX = AdhesionParams(max_pressure=1.0e4, contact_distance=0.005, release_distance=0.02,
                     saturation_threshold=0.0, friction_wet=2.0)


def test_maximal_adhesion_keeps_the_no_penetration_checks_of_the_cloth_tests(device):
    # the self-folding sheet of test_cloth_collisions, soaked (s = s_max), 200x the default pull
    n = 12
    g, t = grid(n, 0.4)
    v = np.stack([g[:, 0] - 0.2, g[:, 2] + 0.01, 0.03 * np.sin(7.0 * g[:, 2])], 1).astype(np.float32)
    ground = _mesh_collider(name="ground", kind="plane", center=(0.0, 0.0, 0.0), normal=(0.0, 1.0, 0.0), size=2.0)
    sc = SceneSpec(cloths=[ClothSpec("c", v, t, initial_saturation=1.18)], colliders=[ground], adhesion=MAX)
    s = ClothSolver(sc, device)
    dt = sc.frame_dt / sc.substeps
    counts, lowest, peak = [], 1.0, 0.0
    for _ in range(24):  # 1 s
        for _ in range(sc.substeps):
            s.step(dt)
            lowest = min(lowest, float(s.x.numpy()[:, 1].min()))
            peak = max(peak, float(s.contact_adhesion.numpy().max()))
        counts.append(edge_triangle_intersections(s.x.numpy(), s.edges, t))
    assert counts == [0] * 24
    assert lowest >= 0.0019  # on top of the ground (thickness 2 mm)
    assert s.x.numpy()[:, 1].max() < 0.1  # it folded into a pile
    st = s.adhesion.stats()
    assert st["cloth_bonds"] > 0 and st["collider_bonds"] > 0 and peak > 0.0

    # a soaked sheet dropped on a ball: no vertex ever inside, and it wraps around the ball
    R = 0.25
    ball = _mesh_collider(name="ball", kind="sphere", center=(0.0, 0.0, 0.0), radius=R)
    v, t = grid(15, 0.8, origin=(-0.4, -0.4), y=0.3)
    sc = SceneSpec(cloths=[ClothSpec("c", v, t, initial_saturation=1.18)], colliders=[ball], adhesion=MAX)
    s = ClothSolver(sc, device)
    dt = sc.frame_dt / sc.substeps
    worst = 0
    for _ in range(12 * sc.substeps):  # 0.5 s
        s.step(dt)
        worst = max(worst, int(convex_inside(s.x.numpy(), ball.vertices, ball.triangles).sum()))
    x = s.x.numpy()
    assert worst == 0
    assert edge_triangle_intersections(x, s.edges, t) == 0
    assert s.adhesion.stats()["collider_bonds"] > 0


def test_wet_state_dict_continuation_is_identical(device):
    s0, sc, n, area = _stacked(0.8)
    dt = sc.frame_dt / sc.substeps
    f = np.zeros((2 * n, 3), np.float32)
    f[n:, 1] = 60.0 * area  # more than it holds: the sheet peels off across the release distance

    def run(s, k):
        for _ in range(k):
            s.external_force.assign(f)
            s.step(dt)

    run(s0, 6)
    saved = s0.state_dict()
    assert "adhesion.active_cloth" in saved
    run(s0, 10)
    s1, *_ = _stacked(0.0)
    s1.load_state_dict(saved)
    run(s1, 10)
    np.testing.assert_array_equal(s0.x.numpy(), s1.x.numpy())
    np.testing.assert_array_equal(s0.contact_adhesion.numpy(), s1.contact_adhesion.numpy())
