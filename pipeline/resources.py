"""Resource checks before a shot is sampled and simulated.

Two checks, both cheap (no sampling, no device allocation):

* :func:`check_scene_size` — on the *unsampled* scene (called by ``build_scene`` before
  ``prepare_scene``): counts the boundary particles the colliders will get, the pore
  particles of the cloths and the particles of each box / sphere source block or nozzle
  layer, analytically (the same per-triangle lattice rule as ``wick.io.sampling``), and
  refuses a scene whose surface samples exceed :data:`MAX_SURFACE_SAMPLES`, or whose source
  block does not fit ``liquid.capacity``. This is what keeps ``wick validate`` of a 10 km
  plane at 0.1 mm particle spacing from sampling 10^16 points.
* :func:`check_memory` — on the sampled scene, before ``Simulation`` is built: estimates
  the device (and, on the CPU device, host) memory from the particle capacity, boundary and
  pore particle counts and mesh sizes, and compares it with what is free: on CUDA
  ``wp.get_device().free_memory``, on the CPU ``MemAvailable`` of ``/proc/meminfo``.

Both raise :class:`ResourceError` (the CLI exits 2) with the estimate and the limit.

The per-element costs (:data:`BYTES_PER`) were measured by summing every Warp array a
``Simulation`` owns after a frame on the CPU device (``tests/test_reliability_resources.py``
checks that the estimate stays between 1x and 2x of that sum); :data:`SAFETY` covers
temporaries of sorts/scans and BVHs that are not attributes.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np

__all__ = ["ResourceError", "ResourceEstimate", "BYTES_PER", "SAFETY", "MAX_SURFACE_SAMPLES",
           "surface_sample_count", "collider_sample_count", "source_block_count", "estimate",
           "check_scene_size", "available_memory", "check_memory", "format_bytes"]

MAX_SURFACE_SAMPLES = 50_000_000
"""Most boundary + pore particles a scene may ask for [count] (about 10 GB of host memory
while sampling; far above any shot that fits a GPU)."""

SAMPLING_HOST_BYTES = 96
"""Host bytes per surface sample while sampling (float64 temporaries + the int32/float32 result) [B]."""

BYTES_PER = {
    "liquid_capacity": 962,   # particle arrays (+ packed (v, V)), neighbour lists (96 + 64 slots), grids (+ sorted points), scratch
    "boundary_particle": 161,  # collider boundary particles (x, v, volume, force, grid + sorted points, bary)
    "pore_particle": 346,      # pore particles: boundary copy (+ its sorted points) + porous-model state + grid, the concurrent
                               # diffusion's positions, on a GPU the attachment's own grid (22nd session)
    "cloth_node": 400,         # PD state, pins, tethers, strain limiting, collision scratch
    "cloth_triangle": 135,     # Dm^-1, weights, hinge / edge share, BVH
    "collider_vertex": 64,     # mesh points (+ animated samples counted separately)
    "collider_triangle": 96,   # indices + BVH
    "collider_sample_point": 12,  # one vec3 per vertex per time sample (deforming colliders)
}
"""Device bytes per element of a scene (measured on the CPU device, see module docstring)."""

SAFETY = 1.25
"""Factor applied to the summed estimate [-]."""

FIXED_BYTES = 16 << 20
"""Fixed device overhead (small arrays, kernels' argument buffers) [B]."""

CUDA_HEADROOM = 256 << 20
"""Free device memory kept back on CUDA (context growth, allocator fragmentation) [B]."""


class ResourceError(Exception):
    """The shot cannot fit the machine (exit code 2); the message holds estimate and limit."""


def format_bytes(n: float) -> str:
    n = float(n)
    for unit, s in (("GiB", 1 << 30), ("MiB", 1 << 20), ("KiB", 1 << 10)):
        if abs(n) >= s:
            return f"{n / s:.2f} {unit}"
    return f"{int(n)} B"


# --------------------------------------------------------------------------------------
# counts
# --------------------------------------------------------------------------------------
def surface_sample_count(vertices, triangles, spacing: float) -> int:
    """Samples ``wick.io.sampling.sample_surface`` will place: sum of n^2 over triangles,
    n = max(1, round(sqrt(area) / spacing)) (exact, without sampling)."""
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    t = np.asarray(triangles, np.int64).reshape(-1, 3)
    if t.shape[0] == 0:
        return 0
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    with np.errstate(invalid="ignore", over="ignore"):
        n = np.maximum(1.0, np.rint(np.sqrt(area) / float(spacing)))
    n = np.where(np.isfinite(n), n, 1.0)
    return int(np.sum(n * n))


def _tri_count(area: float, spacing: float, n_tri: int) -> float:
    """Samples on n_tri congruent triangles of total area `area`."""
    per = area / max(n_tri, 1)
    if not (math.isfinite(per) and per >= 0.0 and spacing > 0.0):
        return math.inf
    q = math.sqrt(per) / spacing
    if q > 1e9:  # beyond any limit; avoid float -> int overflow
        return math.inf
    n = max(1.0, float(round(q)))
    return n_tri * n * n


def _as_count(x: float) -> int:
    """A (possibly infinite) float count as an int, saturating at 2^62."""
    return int(x) if math.isfinite(x) and x < 2.0 ** 62 else 2 ** 62


def collider_sample_count(c, r0: float) -> tuple[int, int, int]:
    """(boundary samples, vertices, triangles) of a collider, analytic colliders included,
    without triangulating them (mirrors ``wick.io.sampling.triangulate_collider``)."""
    s = 2.0 * r0
    if c.boundary_face is not None:
        nv = 0 if c.vertices is None else len(c.vertices)
        nt = 0 if c.triangles is None else len(c.triangles)
        return int(len(c.boundary_face)), nv, nt
    kind = c.kind.lower()
    if kind == "mesh" or c.vertices is not None:
        from wick.io.sampling import lattice_sample_count  # colliders: edge-aligned lattices
        return (lattice_sample_count(c.vertices, c.triangles, s), len(c.vertices), len(c.triangles))
    if kind == "plane":
        k = int(min(64, max(1, math.ceil(c.size / max(64.0 * r0, 1e-9)))))
        return _as_count(k * k * _quad_count(c.size / k, c.size / k, s)), (k + 1) ** 2, 2 * k * k
    if kind == "box":
        ex, ey, ez = (2.0 * float(h) for h in c.half_extents)
        total = 0.0
        for a, b in ((ex, ey), (ey, ez), (ex, ez)):
            total += 2 * _quad_count(a, b, s)
        return _as_count(total), 8, 12
    if kind == "sphere":
        edge0 = c.radius * 4.0 / math.sqrt(10.0 + 2.0 * math.sqrt(5.0))
        sub = 0
        while edge0 / (2 ** sub) > 2.0 * r0 and sub < 7:
            sub += 1
        nt = 20 * 4 ** sub
        if edge0 / (2 ** sub) <= 2.0 * r0:
            return nt, nt // 2 + 2, nt  # edges <= spacing: one sample per face
        return _as_count(_tri_count(4.0 * math.pi * c.radius ** 2, s, nt)), nt // 2 + 2, nt
    return 0, 0, 0


def _quad_count(a: float, b: float, spacing: float) -> float:
    """Samples ``wick.io.sampling.sample_surface_lattice`` puts on an a x b rectangle split
    along a diagonal: the n_a x n_b lattice of its sides, n = ceil(side / spacing), or one
    per triangle when both n are 1."""
    if not (math.isfinite(a) and math.isfinite(b) and spacing > 0.0):
        return math.inf
    na = max(1.0, math.ceil(a / spacing - 1e-3))
    nb = max(1.0, math.ceil(b / spacing - 1e-3))
    return 2.0 if na == 1.0 and nb == 1.0 else na * nb


def source_block_count(src, r0: float) -> int:
    """Particles one box / sphere source emits at once, or one nozzle layer [count]
    (the lattice rules of ``wick.solver.sph.sources``, without building the lattice)."""
    s = 2.0 * r0
    name = type(src).__name__
    if name == "BoxSource":
        n = 1
        for lo, hi in zip(src.lower, src.upper):
            n *= max(1, int(math.floor((float(hi) - float(lo)) / s + 1e-6)))
        return n
    if name == "SphereSource":
        m = int(math.floor(src.radius / s + 1e-6))
        return max(1, int(4.0 / 3.0 * math.pi * (m + 0.5) ** 3))
    if name == "NozzleSource":
        return max(1, int(math.pi * src.radius ** 2 / (s * s * math.sqrt(3.0) / 2.0)) + 7)
    return 0


@dataclass
class ResourceEstimate:
    """What a scene will hold and the memory it needs."""

    liquid_capacity: int = 0
    boundary_particles: int = 0
    pore_particles: int = 0
    cloth_nodes: int = 0
    cloth_triangles: int = 0
    collider_vertices: int = 0
    collider_triangles: int = 0
    collider_sample_points: int = 0
    sources: dict = field(default_factory=dict)
    """Particles per source block / nozzle layer [count], by source name."""
    device_bytes: int = 0
    """Estimated device memory of the Simulation [B]."""
    host_bytes: int = 0
    """Estimated host memory besides the device arrays (sampling, frame copies) [B]."""

    def breakdown(self) -> str:
        return (f"liquid capacity {self.liquid_capacity}, boundary particles {self.boundary_particles}, "
                f"pore particles {self.pore_particles}, cloth nodes {self.cloth_nodes} / triangles "
                f"{self.cloth_triangles}, collider vertices {self.collider_vertices} / triangles "
                f"{self.collider_triangles}")


def estimate(scene) -> ResourceEstimate:
    """Counts and memory of a scene (sampled or not: missing samples are counted analytically)."""
    r0 = float(scene.liquid.particle_radius)
    e = ResourceEstimate(liquid_capacity=int(scene.liquid.capacity))
    for c in scene.colliders:
        b, nv, nt = collider_sample_count(c, r0)
        e.boundary_particles += b
        e.collider_vertices += nv
        e.collider_triangles += nt
        if getattr(c, "points", None) is not None:
            e.collider_sample_points += int(np.asarray(c.points).shape[0]) * nv
    for cl in scene.cloths:
        e.cloth_nodes += len(cl.vertices)
        e.cloth_triangles += len(cl.triangles)
        if cl.pore_face is not None:
            e.pore_particles += int(len(cl.pore_face))
        else:
            e.pore_particles += surface_sample_count(cl.vertices, cl.triangles, 2.0 * r0)
    for src in scene.sources:
        e.sources[getattr(src, "name", type(src).__name__)] = source_block_count(src, r0)
    B = BYTES_PER
    dev = (e.liquid_capacity * B["liquid_capacity"] + e.boundary_particles * B["boundary_particle"]
           + e.pore_particles * B["pore_particle"] + e.cloth_nodes * B["cloth_node"]
           + e.cloth_triangles * B["cloth_triangle"] + e.collider_vertices * B["collider_vertex"]
           + e.collider_triangles * B["collider_triangle"]
           + e.collider_sample_points * B["collider_sample_point"])
    e.device_bytes = int(SAFETY * dev) + FIXED_BYTES
    # host: the sampled specs (face + bary per sample), source lattices, one frame's copies
    e.host_bytes = int((e.boundary_particles + e.pore_particles) * 16 + sum(e.sources.values()) * 12
                       + e.liquid_capacity * 64)
    return e


# --------------------------------------------------------------------------------------
# checks
# --------------------------------------------------------------------------------------
def check_scene_size(scene) -> ResourceEstimate:
    """Refuse, before any sampling, a scene whose surface samples or source blocks are too big.

    Raises ResourceError naming the collider / cloth / source and the count."""
    r0 = float(scene.liquid.particle_radius)
    cap = int(scene.liquid.capacity)
    total = 0
    worst = []
    for c in scene.colliders:
        b, _, _ = collider_sample_count(c, r0)
        total += b
        worst.append((b, f"collider '{c.name}'"))
    for cl in scene.cloths:
        p = int(len(cl.pore_face)) if cl.pore_face is not None else \
            surface_sample_count(cl.vertices, cl.triangles, 2.0 * r0)
        total += p
        worst.append((p, f"cloth '{cl.name}'"))
    if total > MAX_SURFACE_SAMPLES:
        worst.sort(reverse=True)
        who = ", ".join(f"{w} {n}" for n, w in worst[:3])
        raise ResourceError(
            f"the scene needs {total} boundary + pore particles at spacing 2 r0 = {2 * r0:g} m "
            f"({who}); the limit is {MAX_SURFACE_SAMPLES}: raise liquid.particle_radius or make "
            f"the colliders / cloths smaller")
    need_host = total * SAMPLING_HOST_BYTES
    avail, label = _host_available()
    if avail is not None and need_host > avail:
        raise ResourceError(f"sampling {total} boundary + pore particles needs about "
                            f"{format_bytes(need_host)} of host memory; {label} is {format_bytes(avail)}")
    for src in scene.sources:
        n = source_block_count(src, r0)
        kind = "a nozzle layer of" if type(src).__name__ == "NozzleSource" else "a block of"
        if n > cap:
            raise ResourceError(f"source '{getattr(src, 'name', '?')}' emits {kind} {n} particles at spacing "
                                f"{2 * r0:g} m, more than liquid.capacity = {cap}")
    return estimate(scene)


def _host_available() -> tuple[int | None, str]:
    """(bytes, label) of available host memory: MemAvailable of /proc/meminfo (Linux)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024, "MemAvailable (/proc/meminfo)"
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"), "available physical memory"
    except (ValueError, OSError, AttributeError):
        return None, "unknown"


def available_memory(device: str) -> tuple[int | None, str]:
    """(free bytes, label) of a Warp device: CUDA ``free_memory`` or the host's MemAvailable.

    ``WICK_MEMORY_LIMIT`` (bytes, or with a K/M/G suffix) caps the value (farm slots)."""
    avail, label = None, "unknown"
    if str(device).startswith("cuda"):
        try:
            import warp as wp

            d = wp.get_device(device)
            free = getattr(d, "free_memory", None)
            if free:
                avail, label = int(free) - CUDA_HEADROOM, f"free memory of {device} ({d.name})"
        except Exception:
            pass
    else:
        avail, label = _host_available()
    cap = os.environ.get("WICK_MEMORY_LIMIT")
    if cap:
        mult = {"K": 1 << 10, "M": 1 << 20, "G": 1 << 30}.get(cap.strip()[-1:].upper(), 1)
        try:
            lim = int(float(cap.strip().rstrip("kKmMgG")) * mult)
        except ValueError:
            lim = None
        if lim is not None and (avail is None or lim < avail):
            avail, label = lim, "WICK_MEMORY_LIMIT"
    return avail, label


def check_memory(scene, device: str, limit: int | None = None) -> ResourceEstimate:
    """Refuse a scene whose estimated memory exceeds what the device has free.

    Args:
        scene: a (sampled) SceneSpec.
        device: Warp device string ("cpu", "cuda:0").
        limit: bytes to compare with (default: :func:`available_memory`).
    """
    e = estimate(scene)
    label = "given limit"
    if limit is None:
        limit, label = available_memory(device)
    if limit is None:
        return e
    on_cpu = not str(device).startswith("cuda")
    need = e.device_bytes + (e.host_bytes if on_cpu else 0)
    if need > limit:
        raise ResourceError(
            f"the shot needs about {format_bytes(need)} of {'host' if on_cpu else device} memory "
            f"({e.breakdown()}) but {label} is {format_bytes(max(limit, 0))}: lower liquid.capacity, "
            f"raise liquid.particle_radius or use a bigger machine")
    return e
