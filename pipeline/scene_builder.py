"""ShotConfig (validated, world frame) + USD assets -> solver SceneSpec (SI, Y-up).

The only place where config vectors change frame: every position, direction, velocity and
gravity is turned into the solver's Y-up frame here, once. USD assets are converted by
``wick.io.usd_in`` (their own metersPerUnit/upAxis).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from wick.io.frames import axis_matrix, vector_to_solver
from wick.solver import spec as S

from .config import ConfigError, ShotConfig, base_dir


class AssetInputError(Exception):
    """An asset named by the config cannot be used (exit code 2)."""


def _v(v, up):
    return tuple(float(c) for c in vector_to_solver(v, up))


def grid_cloth(name: str, size, resolution, center, orientation: str, up: str):
    """A procedural rectangular sheet: vertices [V,3] (solver frame), triangles [T,3]."""
    nx, ny = int(resolution[0]), int(resolution[1])
    u = np.linspace(-0.5, 0.5, nx) * float(size[0])
    w = np.linspace(-0.5, 0.5, ny) * float(size[1])
    uu, ww = np.meshgrid(u, w, indexing="xy")  # [ny, nx]
    c = np.asarray(vector_to_solver(center, up), np.float64)
    if orientation == "horizontal":  # in the solver's XZ plane, normal +Y
        verts = np.stack([uu, np.zeros_like(uu), ww], axis=-1).reshape(-1, 3)
    else:  # vertical sheet in the XY plane hanging from its top row
        verts = np.stack([uu, -ww, np.zeros_like(uu)], axis=-1).reshape(-1, 3)
    verts = (verts + c).astype(np.float32)
    tris = []
    for j in range(ny - 1):
        for i in range(nx - 1):
            a, b = j * nx + i, j * nx + i + 1
            cc, d = (j + 1) * nx + i, (j + 1) * nx + i + 1
            # alternate the diagonal for an isotropic sheet
            if (i + j) % 2 == 0:
                tris += [(a, cc, b), (b, cc, d)]
            else:
                tris += [(a, cc, d), (a, d, b)]
    tris = np.asarray(tris, np.int32)
    if orientation == "horizontal":
        # make the normals point up (+Y): (b-a)x(c-a) for (a, cc, b) with x along i, z along j
        e1 = verts[tris[:, 1]] - verts[tris[:, 0]]
        e2 = verts[tris[:, 2]] - verts[tris[:, 0]]
        if np.cross(e1, e2)[:, 1].mean() < 0:
            tris = tris[:, [0, 2, 1]]
    return verts, tris


def _edge_indices(edges, nx, ny):
    """Vertex indices of the named border rows (y0, y1) and columns (x0, x1) of a grid cloth."""
    out = []
    for e in edges:
        if e == "y0":
            out += list(range(nx))
        elif e == "y1":
            out += list(range((ny - 1) * nx, ny * nx))
        elif e == "x0":
            out += [j * nx for j in range(ny)]
        elif e == "x1":
            out += [j * nx + nx - 1 for j in range(ny)]
    return out


def _corner_indices(corners, nx, ny):
    table = {"x0y0": 0, "x1y0": nx - 1, "x0y1": (ny - 1) * nx, "x1y1": ny * nx - 1}
    return [table[c] for c in corners]


def build_scene(cfg: ShotConfig) -> S.SceneSpec:
    """Build the SceneSpec; raises ConfigError / AssetInputError (or io AssetError) on bad input."""
    up = cfg.world.up_axis
    root = base_dir(cfg)
    L = cfg.liquid
    liquid = S.LiquidParams(
        particle_radius=L.particle_radius, rest_density=L.rest_density,
        density_tolerance=L.density_tolerance, divergence_tolerance=L.divergence_tolerance,
        min_density_iterations=L.min_density_iterations, max_density_iterations=L.max_density_iterations,
        min_divergence_iterations=L.min_divergence_iterations, max_divergence_iterations=L.max_divergence_iterations,
        density_particle_bound=L.density_particle_bound, divergence_particle_bound=L.divergence_particle_bound,
        xsph_viscosity=L.viscosity, surface_tension=L.surface_tension, adhesion=L.adhesion,
        capacity=L.capacity, mass_min_ratio=L.mass_min_ratio, mass_max_ratio=L.mass_max_ratio,
        cfl_number=L.cfl_number,
        reorder_interval=L.reorder_interval,
        concurrent_lists=L.concurrent_lists, cooperative_lists=L.cooperative_lists, solver_lanes=L.solver_lanes,
        list_lanes=L.list_lanes, sorted_candidates=L.sorted_candidates, row_walks=L.row_walks,
        boundary_near_flags=L.boundary_near_flags, fine_cells=L.fine_cells, solve_unroll=L.solve_unroll,
        fused_warm_start=L.fused_warm_start, fused_normals=L.fused_normals,
        max_fluid_neighbors=L.max_fluid_neighbors, max_boundary_neighbors=L.max_boundary_neighbors,
    )
    if L.domain is not None:
        a = np.asarray(vector_to_solver(L.domain.min, up))
        b = np.asarray(vector_to_solver(L.domain.max, up))
        liquid.domain_min = tuple(map(float, np.minimum(a, b)))
        liquid.domain_max = tuple(map(float, np.maximum(a, b)))

    sources = []
    for src in cfg.sources:
        if src.type == "box":
            a = np.asarray(vector_to_solver(src.lower, up))
            b = np.asarray(vector_to_solver(src.upper, up))
            sources.append(S.BoxSource(tuple(map(float, np.minimum(a, b))), tuple(map(float, np.maximum(a, b))),
                                       _v(src.velocity, up), src.start_time, src.name))
        elif src.type == "sphere":
            sources.append(S.SphereSource(_v(src.center, up), src.radius, _v(src.velocity, up), src.start_time, src.name))
        else:
            sources.append(S.NozzleSource(_v(src.origin, up), _v(src.direction, up), src.radius, src.speed,
                                          src.start_time, src.stop_time, src.name, src.barrel_length))

    colliders = []
    for i, col in enumerate(cfg.colliders):
        if col.type == "plane":
            colliders.append(S.ColliderSpec(name=col.name, kind="plane", center=_v(col.point, up),
                                            normal=_v(col.normal, up), size=col.size,
                                            friction=col.friction, thickness=col.thickness))
        elif col.type == "box":
            he = np.abs(np.asarray(col.half_extents) @ np.abs(axis_matrix(up)))
            colliders.append(S.ColliderSpec(name=col.name, kind="box", center=_v(col.center, up),
                                            half_extents=tuple(map(float, he)), inside=bool(col.inside),
                                            friction=col.friction, thickness=col.thickness))
        elif col.type == "sphere":
            colliders.append(S.ColliderSpec(name=col.name, kind="sphere", center=_v(col.center, up), radius=col.radius,
                                            friction=col.friction, thickness=col.thickness))
        else:
            from wick.io import usd_in

            path = (root / col.file).resolve()
            spec = usd_in.load_collider(str(path), col.prim, frame_start=cfg.shot.frame_start, fps=cfg.shot.fps,
                                        name=col.name)
            spec.friction, spec.thickness = col.friction, col.thickness
            colliders.append(spec)

    cloths = []
    for c in cfg.cloths:
        M = c.material
        mat = S.ClothMaterial(areal_density=M.areal_density, stretch_stiffness=M.stretch_stiffness,
                              shear_stiffness=M.shear_stiffness, bend_stiffness=M.bend_stiffness, damping=M.damping,
                              thickness=M.thickness, friction=M.friction, stretch_limit=M.stretch_limit,
                              compress_limit=M.compress_limit, porosity=M.porosity)
        if c.grid is not None:
            verts, tris = grid_cloth(c.name, c.grid.size, c.grid.resolution, c.grid.center, c.grid.orientation, up)
            pins = sorted(set(list(c.pins.indices) + _corner_indices(c.pins.corners, *c.grid.resolution)
                              + _edge_indices(c.pins.edges, *c.grid.resolution)))
            spec = S.ClothSpec(name=c.name, vertices=verts, triangles=tris, material=mat,
                               pin_indices=np.asarray(sorted(set(pins)), np.int32),
                               source_path=f"grid {c.grid.resolution[0]}x{c.grid.resolution[1]}")
        else:
            from wick.io import usd_in

            path = (root / c.usd.file).resolve()
            spec = usd_in.load_cloth(str(path), c.usd.prim, name=c.name, material=mat,
                                     pin_primvar=c.pins.primvar, pin_indices=list(c.pins.indices),
                                     drop_degenerate=c.drop_degenerate,
                                     frame_start=cfg.shot.frame_start, fps=cfg.shot.fps)
        nverts = len(spec.vertices)
        bad = [int(i) for i in spec.pin_indices if i < 0 or i >= nverts]
        if bad:
            raise ConfigError(f"pin indices {bad[:5]} out of range for {nverts} vertices", cfg._source_path,
                              f"cloths.{c.name}.pins.indices")
        spec.initial_velocity = _v(c.initial_velocity, up)
        spec.initial_saturation = c.initial_saturation
        cloths.append(spec)

    P = cfg.porous
    A = cfg.cloth_adhesion
    scene = S.SceneSpec(
        gravity=_v(cfg.world.gravity, up), liquid=liquid, sources=sources, colliders=colliders, cloths=cloths,
        cloth=S.ClothParams(pd_iterations=cfg.cloth_solver.pd_iterations, chebyshev_rho=cfg.cloth_solver.chebyshev_rho,
                            jacobi_omega=cfg.cloth_solver.jacobi_omega,
                            strain_limit_iterations=cfg.cloth_solver.strain_limit_iterations,
                            pd_split=cfg.cloth_solver.pd_split, node_block_dim=cfg.cloth_solver.node_block_dim,
                            persistent_loops=cfg.cloth_solver.persistent_loops,
                            gather_lanes=cfg.cloth_solver.gather_lanes),
        collision=S.CollisionParams(cfg.collision.self_collision, cfg.collision.ccd, cfg.collision.iterations,
                                    concurrent_contacts=cfg.collision.concurrent_contacts,
                                    incremental=cfg.collision.incremental,
                                    edge_max_registers=cfg.collision.edge_max_registers,
                                    edge_block_dim=cfg.collision.edge_block_dim,
                                    candidate_lists=cfg.collision.candidate_lists,
                                    list_capacity=cfg.collision.list_capacity,
                                    list_margin=cfg.collision.list_margin,
                                    bvh_constructor=cfg.collision.bvh_constructor,
                                    skip_unchanged_refits=cfg.collision.skip_unchanged_refits,
                                    static_test_in_iterations=cfg.collision.static_test_in_iterations,
                                    peel_first_iteration=cfg.collision.peel_first_iteration),
        porous=S.PorousParams(enabled=P.enabled, k_p=P.k_p, k_a=P.k_a, k_d=P.k_d, s_max=P.s_max,
                              cone_angle_deg=P.cone_angle_deg, eta_d=P.eta_d, epsilon=P.epsilon,
                              diffusion_substeps=P.diffusion_substeps, diffusion_interval=P.diffusion_interval,
                              concurrent_diffusion=P.concurrent_diffusion,
                              drip_limit_frames=P.drip_limit_frames,
                              drip_max_speed=P.drip_max_speed),
        coupling=S.CouplingParams(added_mass=cfg.coupling.added_mass, tangential=cfg.coupling.tangential,
                                  attach_depth=cfg.coupling.attach_depth, ccd_impulse=cfg.coupling.ccd_impulse,
                                  concurrent_cloth=cfg.coupling.concurrent_cloth,
                                  compliant_pores=cfg.coupling.compliant_pores,
                                  overlap_cloth_prep=cfg.coupling.overlap_cloth_prep,
                                  side_after_lists=cfg.coupling.side_after_lists,
                                  cooperative_walks=cfg.coupling.cooperative_walks,
                                  pore_walk_lanes=cfg.coupling.pore_walk_lanes,
                                  liquid_walk_lanes=cfg.coupling.liquid_walk_lanes,
                                  pore_pair_lists=cfg.coupling.pore_pair_lists,
                                  pore_pair_skin=cfg.coupling.pore_pair_skin,
                                  max_pore_pairs=cfg.coupling.max_pore_pairs),
        adhesion=S.AdhesionParams(enabled=A.enabled, max_pressure=A.max_pressure, contact_distance=A.contact_distance,
                                  release_distance=A.release_distance, saturation_threshold=A.saturation_threshold,
                                  cloth_cloth=A.cloth_cloth, cloth_collider=A.cloth_collider,
                                  friction_dry=A.friction_dry, friction_wet=A.friction_wet,
                                  normal_cosine=A.normal_cosine),
        frame_dt=1.0 / cfg.shot.fps, substeps=cfg.shot.substeps, seed=cfg.shot.seed,
    )
    from wick.io.sampling import prepare_scene

    from .resources import check_scene_size

    check_scene_size(scene)  # refuse oversized sampling / source blocks before doing any (issue 8)
    return prepare_scene(scene)
