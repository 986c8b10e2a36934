"""Warp (CPU device) back end of the VDB rasterisers in `wick.io.vdb_out`.

Same results as the numpy reference (to float32 rounding), much faster: a BVH closest-point
query (``wp.mesh_query_point_no_sign``) per candidate voxel for the cloth wetness, and a
hash-grid neighbour query per candidate voxel for the union of particle spheres. Always runs
on Warp's ``cpu`` device, so ``wick run`` on a GPU node and ``wick export-volumes`` on a CPU
node give the same voxels. Candidate voxels come from `wick.io.vdb_out.candidate_voxels`.
"""

from __future__ import annotations

import numpy as np
import warp as wp

wp.set_module_options({"enable_backward": False})  # forward-only kernels (compile time)


def _quiet_if_fresh() -> None:
    """In a process that has not started Warp yet (``wick export-volumes``), skip the init
    banner and module-load lines; a running simulation keeps its own settings."""
    try:
        from warp._src import context as _ctx

        fresh = getattr(_ctx, "runtime", None) is None
    except ImportError:  # older layout
        fresh = True
    if fresh:
        if hasattr(wp, "LOG_WARNING"):
            wp.config.log_level = wp.LOG_WARNING
        wp.config.quiet = True


_quiet_if_fresh()
_DEVICE = "cpu"
_BIG = 1.0e30


@wp.kernel
def closest_saturation(
    mesh: wp.uint64,
    indices: wp.array(dtype=wp.int32),
    sat: wp.array(dtype=wp.float32),
    ijk: wp.array(dtype=wp.vec3i),
    voxel: float,
    max_dist: float,
    out_dist: wp.array(dtype=wp.float32),
    out_sat: wp.array(dtype=wp.float32),
):
    """Distance from each voxel centre (i, j, k) * voxel to the mesh and the saturation
    interpolated at the closest point; distance 1e30 when no face is within max_dist."""
    t = wp.tid()
    v = ijk[t]
    c = wp.vec3(float(v[0]) * voxel, float(v[1]) * voxel, float(v[2]) * voxel)
    q = wp.mesh_query_point_no_sign(mesh, c, max_dist)
    if q.result:
        p = wp.mesh_eval_position(mesh, q.face, q.u, q.v)
        out_dist[t] = wp.length(c - p)
        i0 = indices[3 * q.face + 0]
        i1 = indices[3 * q.face + 1]
        i2 = indices[3 * q.face + 2]
        out_sat[t] = q.u * sat[i0] + q.v * sat[i1] + (1.0 - q.u - q.v) * sat[i2]
    else:
        out_dist[t] = 1.0e30
        out_sat[t] = 0.0


@wp.kernel
def sphere_union_sdf(
    grid: wp.uint64,
    x: wp.array(dtype=wp.vec3),
    r: wp.array(dtype=wp.float32),
    ijk: wp.array(dtype=wp.vec3i),
    voxel: float,
    reach: float,
    out_sdf: wp.array(dtype=wp.float32),
):
    """min_i (|c - x_i| - r_i) over the particles within `reach` of the voxel centre c."""
    t = wp.tid()
    v = ijk[t]
    c = wp.vec3(float(v[0]) * voxel, float(v[1]) * voxel, float(v[2]) * voxel)
    best = float(1.0e30)
    query = wp.hash_grid_query(grid, c, reach)
    index = int(0)
    while wp.hash_grid_query_next(query, index):
        d = wp.length(c - x[index]) - r[index]
        best = wp.min(best, d)
    out_sdf[t] = best


def _init():
    wp.init()


def wetness_query(points, triangles, wetness, ijk, voxel: float, max_dist: float):
    """(dist float64 [M], saturation float64 [M]) at the voxels `ijk` (int [M, 3])."""
    _init()
    if len(ijk) == 0:
        return np.zeros(0), np.zeros(0)
    with wp.ScopedDevice(_DEVICE):
        mesh = wp.Mesh(points=wp.array(np.asarray(points, np.float32), dtype=wp.vec3),
                       indices=wp.array(np.asarray(triangles, np.int32).reshape(-1), dtype=wp.int32))
        idx = wp.array(np.asarray(triangles, np.int32).reshape(-1), dtype=wp.int32)
        sat = wp.array(np.asarray(wetness, np.float32), dtype=wp.float32)
        vox = wp.array(np.asarray(ijk, np.int32), dtype=wp.vec3i)
        d = wp.zeros(len(ijk), dtype=wp.float32)
        s = wp.zeros(len(ijk), dtype=wp.float32)
        wp.launch(closest_saturation, dim=len(ijk),
                  inputs=[mesh.id, idx, sat, vox, float(voxel), float(max_dist)], outputs=[d, s])
        return d.numpy().astype(np.float64), s.numpy().astype(np.float64)


def sphere_query(x, radii, ijk, voxel: float, reach: float):
    """Signed distance float64 [M] to the union of spheres at the voxels `ijk`."""
    _init()
    if len(ijk) == 0 or len(x) == 0:
        return np.full(len(ijk), _BIG)
    with wp.ScopedDevice(_DEVICE):
        xs = wp.array(np.asarray(x, np.float32), dtype=wp.vec3)
        rs = wp.array(np.asarray(radii, np.float32), dtype=wp.float32)
        grid = wp.HashGrid(128, 128, 128)
        grid.build(xs, float(reach))
        vox = wp.array(np.asarray(ijk, np.int32), dtype=wp.vec3i)
        out = wp.zeros(len(ijk), dtype=wp.float32)
        wp.launch(sphere_union_sdf, dim=len(ijk),
                  inputs=[grid.id, xs, rs, vox, float(voxel), float(reach)], outputs=[out])
        return out.numpy().astype(np.float64)
