"""The seed's scenes as configs: full sizes match Table 2 within 1 %, CI sizes stay small."""

from pathlib import Path

import numpy as np
import pytest

from wick.pipeline.config import load_config
from wick.solver import spec as S
from wick.solver.sph.sources import box_lattice, sphere_lattice, square_disc

SHOTS = Path(__file__).resolve().parents[1] / "configs" / "shots"

# Table 2 of the seed paper: (cloth nodes, SPH particles) per figure.
TABLE2 = {"fig1_full": (14569, 74088), "fig2_full": (14569, 74088), "fig3_full": (18199, 405224)}


def _particles(scene: S.SceneSpec) -> int:
    sp = 2.0 * scene.liquid.particle_radius
    n = 0
    for src in scene.sources:
        if isinstance(src, S.BoxSource):
            n += len(box_lattice(src.lower, src.upper, sp))
        elif isinstance(src, S.SphereSource):
            n += len(sphere_lattice(src.center, src.radius, sp))
        else:
            layers = int(np.ceil((src.stop_time - src.start_time) * src.speed / sp))
            n += layers * len(square_disc(src.radius, sp, src.direction))
    return n


def _scene(name):
    from wick.pipeline.scene_builder import build_scene

    return build_scene(load_config(SHOTS / f"{name}.yaml"))


@pytest.mark.parametrize("name", sorted(TABLE2))
def test_full_scenes_match_table2(name):
    cfg = load_config(SHOTS / f"{name}.yaml")
    assert cfg.shot.fps == 30  # frame = 1/30 s as in the paper
    scene = _scene(name)
    nodes = sum(len(c.vertices) for c in scene.cloths)
    particles = _particles(scene)
    want_nodes, want_particles = TABLE2[name]
    assert abs(nodes - want_nodes) / want_nodes <= 0.01, (nodes, want_nodes)
    assert abs(particles - want_particles) / want_particles <= 0.01, (particles, want_particles)
    assert scene.liquid.capacity >= particles
    # the seed's constants are the defaults
    P = scene.porous
    assert (P.k_p, P.k_d, P.s_max, P.cone_angle_deg, P.eta_d) == (16.8, 0.1, 1.18, 80.0, 0.01)
    assert scene.liquid.xsph_viscosity == 0.01


@pytest.mark.parametrize("name", ["demo", "fig2_small", "fig3_small", "usd_drape"])
def test_ci_scenes_are_small(name):
    scene = _scene(name)
    assert _particles(scene) <= 5000
    assert sum(len(c.vertices) for c in scene.cloths) <= 1000
