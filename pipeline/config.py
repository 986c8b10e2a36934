"""Shot configuration: YAML layers validated by pydantic.

Layers, lowest first: ``configs/defaults.yaml`` < the shot file < ``--set dotted.key=value``
overrides. Every length in a config is in metres, every time in seconds from the first frame
of the shot, every vector in the shot's world frame (``world.up_axis``); the runner converts
to the solver frame (SI, Y-up) once.

Errors are raised as :class:`ConfigError` naming the file, the key path and, where the YAML
has one, the line.
"""

from __future__ import annotations

import copy
import math
import os
from pathlib import Path
from typing import Annotated, Any, Literal, Optional, Union

import yaml
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, field_validator, model_validator

DEFAULTS_PATH = Path(__file__).resolve().parent.parent / "configs" / "defaults.yaml"
if not DEFAULTS_PATH.exists():  # installed (non-editable): configs ship as package data
    from importlib.resources import files as _files

    DEFAULTS_PATH = Path(str(_files("wick.configs") / "defaults.yaml"))

MAX_CONFIG_BYTES = 1 << 20
"""Config files larger than 1 MiB are refused (no legitimate shot needs more)."""
MAX_ALIASES = 100
"""YAML alias references allowed in one file (alias 'billion laughs' bombs are refused)."""
MAX_SCALAR_CHARS = 64 * 1024
"""Longest scalar accepted in a config [characters]."""
MAX_GRID_VERTICES = 1 << 20
"""Most vertices of one procedural grid cloth (1024 x 1024) [count]."""


class ConfigError(Exception):
    """A config that cannot be used. The message names the file, key path and line."""

    def __init__(self, message: str, file: str | None = None, key: str | None = None, line: int | None = None):
        self.file, self.key, self.line = file, key, line
        where = []
        if file:
            where.append(f"{file}" + (f":{line}" if line else ""))
        if key:
            where.append(f"key '{key}'")
        super().__init__((" ".join(where) + ": " if where else "") + message)


# ======================================================================================
# Schema
# ======================================================================================
MAX_COORD = 1.0e6
"""Largest magnitude of a vector component in a config [m, m/s, m/s^2] (float32 stays exact enough)."""
Coord = Annotated[float, Field(ge=-MAX_COORD, le=MAX_COORD)]
Vec3 = tuple[Coord, Coord, Coord]


class _Model(BaseModel):
    # allow_inf_nan=False: every float of a config must be finite (NaN / .inf are refused by key)
    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)


def _finite_vec(v):
    if v is not None:
        for c in v:
            if not math.isfinite(c):
                raise ValueError("components must be finite numbers")
    return v


class ShotSection(_Model):
    name: str = Field("shot", min_length=1, max_length=128, pattern=r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$",
                      description="Shot name; used in output file names [-].")
    fps: float = Field(24.0, gt=0, le=1000, description="Frames per second [1/s].")
    frame_start: int = Field(1001, ge=0, le=10_000_000, description="First frame number [frame].")
    frame_end: int = Field(1048, ge=0, le=10_000_000, description="Last frame number, inclusive [frame].")
    substeps: int = Field(8, ge=1, le=1000, description="Fixed substeps per frame [count]; dt = 1/(fps*substeps).")
    device: str = Field("auto", pattern=r"^(auto|cpu|cuda(:\d+)?)$",
                        description="Warp device: auto (cuda if present, else cpu), cpu, cuda or cuda:N.")
    seed: int = Field(0, ge=0, le=2**31 - 1, description="Random seed for particle sampling [-].")
    deterministic: bool = Field(False, description="GPU: Warp's run-to-run deterministic atomics (bitwise repeatable on one GPU architecture, slower); CPU runs are always bitwise repeatable. In this mode the liquid's boundary reactions add up in int64 fixed point and the cloth contact kernels get larger atomic record buffers, so dense contact drops no records (docs/reliability.md, 'Atomic records in heavy contact').")
    deterministic_max_records: int = Field(0, ge=0, le=4096, description="With deterministic: Warp's deterministic_max_records, the atomic records per thread and per target its buffers hold at least (0: Warp's own count of atomic sites). Each buffer costs this x launch size x (8 B + value size) of GPU memory.")
    pipelined_frames: bool = Field(True, description="Speed choice: frame N's checks (blow-up, mass ledger, capacity) and the copies of its output run on the host while frame N+1 simulates on the device. A failed check still stops the shot at frame N with nothing of frame N written (the frame simulated ahead is dropped); not ahead of a checkpoint frame, the last frame or a requested stop. The frames are bitwise the same either way.")

    @model_validator(mode="after")
    def _range(self):
        if self.frame_end < self.frame_start:
            raise ValueError(f"frame_end ({self.frame_end}) is before frame_start ({self.frame_start})")
        return self


class WorldSection(_Model):
    up_axis: Literal["Y", "Z"] = Field("Y", description="Up axis of config vectors and of the output caches.")
    gravity: Vec3 = Field((0.0, -9.81, 0.0), description="Gravity in the world frame [m/s^2].")
    meters_per_unit: float = Field(1.0, gt=0, le=1e3, description="Output cache units: metres per USD unit [m].")

    _v = field_validator("gravity")(classmethod(lambda cls, v: _finite_vec(v)))


class DomainSection(_Model):
    min: Vec3 = Field(..., description="Lower corner of the kill box [m].")
    max: Vec3 = Field(..., description="Upper corner of the kill box [m].")

    @model_validator(mode="after")
    def _ordered(self):
        if any(a >= b for a, b in zip(self.min, self.max)):
            raise ValueError("domain.min must be below domain.max on every axis")
        return self


class LiquidSection(_Model):
    particle_radius: float = Field(0.005, gt=1e-5, le=1.0, description="Nominal particle radius r0 [m]; support h = 4 r0.")
    rest_density: float = Field(1000.0, gt=1.0, le=1e5, description="Rest density rho0 [kg/m^3].")
    density_tolerance: float = Field(0.001, gt=0, le=0.1, description="Max average density error of the constant-density solve [fraction of rho0].")
    divergence_tolerance: float = Field(0.001, gt=0, le=0.1, description="Max average divergence error per step [fraction of rho0].")
    min_density_iterations: int = Field(2, ge=1, le=1000, description="Minimum constant-density iterations [count].")
    max_density_iterations: int = Field(100, ge=1, le=10000, description="Iteration cap of the constant-density solve [count].")
    min_divergence_iterations: int = Field(1, ge=1, le=1000, description="Minimum divergence-free iterations [count].")
    max_divergence_iterations: int = Field(100, ge=1, le=10000, description="Iteration cap of the divergence-free solve [count].")
    density_particle_bound: float = Field(10.0, ge=0, le=1e6, description="The constant-density solve also continues while one particle's "
                                          "density error exceeds this multiple of density_tolerance (0: the average alone, as in "
                                          "Bender & Koschier 2017) [-].")
    divergence_particle_bound: float = Field(0.0, ge=0, le=1e6, description="The same per-particle bound for the divergence-free solve, "
                                             "a multiple of divergence_tolerance (0: the average alone, the paper's criterion) [-].")
    viscosity: float = Field(0.01, ge=0, le=1.0, description="XSPH viscosity k^v (seed 0.01) [-].")
    surface_tension: float = Field(0.05, ge=0, le=100.0, description="Akinci 2013 cohesion coefficient gamma [-].")
    adhesion: float = Field(0.05, ge=0, le=100.0, description="Akinci 2013 adhesion coefficient beta [-].")
    capacity: int = Field(100_000, ge=1, le=100_000_000, description="Particle capacity on the device [count].")
    mass_min_ratio: float = Field(0.1, gt=0, lt=1, description="m_f,min / nominal particle mass [-].")
    mass_max_ratio: float = Field(1.0, gt=0, le=4, description="m_f,max / nominal particle mass [-].")
    cfl_number: float = Field(0.4, gt=0, le=2, description="CFL factor for the dt warning [-].")
    max_fluid_neighbors: int = Field(64, ge=8, le=1024, description="Width of the fluid neighbour lists (4 bytes x this per particle of capacity); more neighbours are dropped with a warning [count].")
    max_boundary_neighbors: int = Field(48, ge=8, le=1024, description="Width of the collider/pore neighbour lists; as above [count].")
    reorder_interval: int = Field(10, ge=0, le=100000, description="Sort the particles by grid cell every this many substeps, for coherent memory reads (0 = never) [substeps].")
    solver_lanes: Literal["auto", 1, 2, 4, 8] = Field("auto", description="GPU speed choice: threads per particle in the DFSPH pressure iterations (each gathers every n-th neighbour, warp shuffles add them up); 1 = one thread per particle; auto = 4, 2 or 1 by the capacity (4 up to ~135k particles on an H100, 1 from ~270k: with more, one thread per particle already fills the GPU). The CPU always uses 1.")
    cooperative_lists: bool = Field(False, description="GPU speed choice: build the neighbour lists with 32 lanes per particle, one grid cell each (the same lists in the same order).")
    list_lanes: Literal["auto", 1, 2, 4, 8] = Field(1, description="GPU speed choice: threads per particle building the neighbour lists (each walks its own run of the 27 grid cells, counts, a warp scan places its neighbours, a second walk writes them: the same lists in the same order). 1 = one thread walking all 27 cells (the default: 4 lanes were slower on an H200); auto = 8, 4, 2 or 1 by the capacity. The CPU always uses one.")
    sorted_candidates: bool = Field(True, description="GPU speed choice: the liquid and boundary grids keep each sorted slot's position and support (16 bytes per point), so the neighbour-list builds read each candidate with one load and its index only when it is a neighbour (the same lists in the same order).")
    boundary_near_flags: bool = Field(False, description="GPU speed choice: the boundary grid keeps a flag per bucket set around every boundary particle (4 bytes per bucket), so a liquid particle with no collider or pore particle in its 27 grid cells skips the walk that builds its empty fluid-boundary list (the same lists).")
    fused_warm_start: bool = Field(True, description="GPU speed choice: the divergence-free solve's warm start is summed in the same pass over the neighbour lists as the densities and factors alpha (one pass less per substep; the same arithmetic).")
    fused_normals: bool = Field(False, description="GPU speed choice: the surface normals (surface tension on) are summed in the divergence solve's warm-start pass over the neighbour lists instead of a pass of their own (the same normals). Off until timed.")
    solve_unroll: int = Field(1, ge=1, le=4, description="GPU speed choice: pressure iterations per pass of each DFSPH solve's device loop. Above 1 the first iteration runs ahead of the loop and each pass runs this many, the later ones doing nothing once the solve has stopped, so a CUDA graph checks the loop's condition once per this many iterations. Bitwise the same solve.")
    fine_cells: bool = Field(False, description="GPU speed choice: the liquid's and the boundary's grids have cells of half the largest support radius, and the neighbour-list builds walk the 125 cells around a particle (25 rows of 5) instead of 27: about 0.58 of the candidates, the same neighbours (listed in the finer cells' order, so sums may round differently).")
    row_walks: bool = Field(True, description="GPU speed choice: the neighbour-list builds walk the 27 cells around a particle as 9 rows of 3 cells along x, each row one range of the grid's sorted slots where it lies inside one brick of 8 cells of the grid's hash (two lookups instead of six); the same lists in the same order. Off: cell by cell.")
    concurrent_lists: bool = Field(True, description="CUDA only: build the liquid-boundary neighbour lists on a second stream, beside the liquid-liquid lists (the same lists; a GPU speed choice).")
    domain: Optional[DomainSection] = Field(None, description="Kill box; liquid leaving it is removed and counted [m].")


class BoxSourceCfg(_Model):
    type: Literal["box"]
    name: str = "box"
    lower: Vec3 = Field(..., description="Lower corner [m].")
    upper: Vec3 = Field(..., description="Upper corner [m].")
    velocity: Vec3 = Field((0.0, 0.0, 0.0), description="Initial velocity [m/s].")
    start_time: float = Field(0.0, ge=0, description="Time the block appears [s].")

    @model_validator(mode="after")
    def _ordered(self):
        _finite_vec(self.lower), _finite_vec(self.upper), _finite_vec(self.velocity)
        if any(a >= b for a, b in zip(self.lower, self.upper)):
            raise ValueError("lower must be below upper on every axis")
        return self


class SphereSourceCfg(_Model):
    type: Literal["sphere"]
    name: str = "sphere"
    center: Vec3 = Field(..., description="Centre [m].")
    radius: float = Field(..., gt=0, le=100, description="Radius [m].")
    velocity: Vec3 = Field((0.0, 0.0, 0.0), description="Initial velocity [m/s].")
    start_time: float = Field(0.0, ge=0, description="Time the sphere appears [s].")


class NozzleSourceCfg(_Model):
    type: Literal["nozzle"]
    name: str = "nozzle"
    origin: Vec3 = Field(..., description="Centre of the nozzle disc [m].")
    direction: Vec3 = Field(..., description="Stream direction [-] (normalised).")
    radius: float = Field(..., gt=0, le=10, description="Nozzle radius [m].")
    speed: float = Field(..., gt=0, le=1000, description="Inflow speed [m/s].")
    start_time: float = Field(0.0, ge=0, description="Start of emission [s].")
    stop_time: float = Field(1.0e9, ge=0, description="End of emission [s].")
    barrel_length: Optional[float] = Field(None, ge=0, le=10, description="Length of the nozzle's barrel along the stream [m]: "
                                           "the liquid inside it leaves every substep at the nozzle velocity, as the liquid "
                                           "behind a real nozzle pushes the stream (null: 4 particle radii, one kernel "
                                           "support; 0: none, and the stream breaks up at the nozzle).")

    @model_validator(mode="after")
    def _check(self):
        if sum(c * c for c in self.direction) < 1e-12:
            raise ValueError("direction must be non-zero")
        if self.stop_time <= self.start_time:
            raise ValueError("stop_time must be after start_time")
        return self


SourceCfg = Annotated[Union[BoxSourceCfg, SphereSourceCfg, NozzleSourceCfg], Field(discriminator="type")]


class UsdRef(_Model):
    file: str = Field(..., min_length=1, description="USD file, relative to the shot file.")
    prim: str = Field(..., pattern=r"^/", description="Prim path in that file.")


class _ColliderBase(_Model):
    name: str = Field("collider", pattern=r"^[A-Za-z_][A-Za-z0-9_]*$")
    friction: float = Field(0.3, ge=0, le=10, description="Coulomb friction against cloth [-].")
    thickness: float = Field(0.0, ge=0, le=1, description="Extra contact offset for cloth [m].")


class PlaneColliderCfg(_ColliderBase):
    type: Literal["plane"]
    point: Vec3 = Field((0.0, 0.0, 0.0), description="A point on the plane [m].")
    normal: Vec3 = Field((0.0, 1.0, 0.0), description="Plane normal (solid below) [-].")
    size: float = Field(10.0, gt=0, le=1e4, description="Edge of the square patch that samples the plane [m].")


class BoxColliderCfg(_ColliderBase):
    type: Literal["box"]
    center: Vec3 = Field(..., description="Centre [m].")
    half_extents: Vec3 = Field(..., description="Half sizes [m].")
    inside: bool = Field(False, description="True: liquid is kept inside (a tank); False: a solid box.")

    @field_validator("half_extents")
    @classmethod
    def _pos(cls, v):
        if any(not (c > 0) for c in v):
            raise ValueError("half_extents must be positive")
        return v


class SphereColliderCfg(_ColliderBase):
    type: Literal["sphere"]
    center: Vec3 = Field(..., description="Centre [m].")
    radius: float = Field(..., gt=0, le=1e3, description="Radius [m].")


class UsdColliderCfg(_ColliderBase):
    type: Literal["usd"]
    file: str = Field(..., min_length=1, description="USD file, relative to the shot file.")
    prim: str = Field(..., pattern=r"^/", description="Mesh prim path (time-sampled transforms or points are followed).")


ColliderCfg = Annotated[
    Union[PlaneColliderCfg, BoxColliderCfg, SphereColliderCfg, UsdColliderCfg], Field(discriminator="type")
]


class MaterialCfg(_Model):
    areal_density: float = Field(0.2, gt=0, le=100, description="Solid mass per area [kg/m^2].")
    stretch_stiffness: float = Field(1.0e3, gt=0, description="In-plane stiffness beyond the rest length [N/m] "
                                     "(tension = k (stretch - 1); woven cotton ~1e3-1e5).")
    shear_stiffness: float = Field(1.0e2, ge=0, description="Shear weight [N/m].")
    bend_stiffness: float = Field(1.0e-3, ge=0, description="Bending weight [N m].")
    damping: float = Field(0.01, ge=0, le=100, description="Velocity damping [1/s].")
    thickness: float = Field(0.002, gt=0, le=0.5, description="Collision thickness [m].")
    friction: float = Field(0.3, ge=0, le=10, description="Friction coefficient [-].")
    stretch_limit: float = Field(1.1, ge=1.0, le=10, description="Max principal stretch [-].")
    compress_limit: float = Field(0.95, gt=0, le=1.0, description="Min principal stretch [-].")
    porosity: float = Field(0.5, gt=0, lt=1, description="Pore fraction 1 - Phi (seed eq 1) [-].")


class GridClothCfg(_Model):
    size: tuple[float, float] = Field(..., description="Width and depth of a procedural sheet [m].")
    resolution: tuple[int, int] = Field(..., description="Vertices along width and depth [count].")
    center: Vec3 = Field((0.0, 1.0, 0.0), description="Sheet centre [m].")
    orientation: Literal["horizontal", "vertical"] = Field("horizontal", description="Horizontal (normal up) or vertical (hanging).")

    @field_validator("size")
    @classmethod
    def _size(cls, v):
        if any(not (c > 0) for c in v):
            raise ValueError("size must be positive")
        return v

    @field_validator("resolution")
    @classmethod
    def _res(cls, v):
        if any(c < 2 or c > 4096 for c in v):
            raise ValueError("resolution must be between 2 and 4096 per side")
        if v[0] * v[1] > MAX_GRID_VERTICES:
            raise ValueError(f"resolution {v[0]}x{v[1]} has more than {MAX_GRID_VERTICES} vertices")
        return v


class PinsCfg(_Model):
    primvar: Optional[str] = Field("wick:pin", description="Vertex primvar marking pinned vertices (> 0.5).")
    indices: list[int] = Field(default_factory=list, description="Pinned vertex indices.")
    corners: list[Literal["x0y0", "x1y0", "x0y1", "x1y1"]] = Field(default_factory=list, description="Pinned corners of a grid cloth.")
    edges: list[Literal["x0", "x1", "y0", "y1"]] = Field(default_factory=list, description="Pinned border rows/columns of a grid cloth: y0 = the first row (the top of a vertical sheet), y1 = the last row, x0 / x1 = the first / last column.")


class ClothCfg(_Model):
    name: str = Field(..., pattern=r"^[A-Za-z_][A-Za-z0-9_]*$")
    usd: Optional[UsdRef] = None
    grid: Optional[GridClothCfg] = None
    material: MaterialCfg = Field(default_factory=MaterialCfg)
    pins: PinsCfg = Field(default_factory=PinsCfg)
    initial_velocity: Vec3 = Field((0.0, 0.0, 0.0), description="Initial velocity [m/s].")
    initial_saturation: float = Field(0.0, ge=0, le=2, description="Initial saturation s_n [-].")
    drop_degenerate: bool = Field(True, description="Drop degenerate triangles (with a warning) instead of failing.")

    @model_validator(mode="after")
    def _one(self):
        if (self.usd is None) == (self.grid is None):
            raise ValueError("give exactly one of 'usd' or 'grid'")
        if self.usd is not None and (self.pins.corners or self.pins.edges):
            raise ValueError("pins.corners and pins.edges name rows of a grid cloth; a USD cloth is pinned by "
                             "pins.primvar or pins.indices")
        return self


class ClothSolverSection(_Model):
    pd_iterations: int = Field(20, ge=1, le=1000, description="Jacobi PD iterations per substep [count].")
    chebyshev_rho: float = Field(0.9, ge=0, lt=1, description="Chebyshev spectral radius estimate [-].")
    jacobi_omega: float = Field(0.66, gt=0, le=1, description="Jacobi under-relaxation [-].")
    strain_limit_iterations: int = Field(16, ge=0, le=1000, description="Edge strain-limiting passes per substep after PD [count].")
    pd_split: bool = Field(True, description="Run each PD iteration as two launches (each constraint projected once, "
                           "then gathered per node) instead of one fused launch; the same result, a GPU speed choice "
                           "(fig1_full on an H100: cloth PD 14.5 -> 8.7 ms per frame).")
    persistent_loops: bool = Field(False, description="Run all PD iterations of a substep in one launch, and all its "
                                   "strain-limiting passes in another, with grid-wide barriers between the passes "
                                   "instead of one launch per pass (the same result; a GPU speed choice, measured no "
                                   "faster on an H100, so off). Turn it off again if a run stops with 'grid barrier "
                                   "timed out' (a GPU shared with other work).")
    gather_lanes: Literal["auto", 1, 2, 4, 8, 16, 32] = Field(
        "auto", description="GPU speed choice: threads per cloth node in the PD's global step and the strain-limiting "
        "passes (the node's gather over its triangles, hinges or edges split over that many lanes of a warp); 1 = one "
        "thread per node; auto = 8, fewer for cloths of more than ~67k nodes on an H100. The CPU always uses 1.")
    node_block_dim: Literal[64, 128, 256] = Field(256, description="GPU speed choice: threads per block of the launches "
                                                  "over cloth nodes and constraints (PD, strain limiting, wet bonds, vertex "
                                                  "and collider contacts); the same result.")


class CollisionSection(_Model):
    self_collision: bool = Field(True, description="Cloth-cloth collisions.")
    ccd: bool = Field(True, description="Continuous collision detection.")
    iterations: int = Field(4, ge=1, le=100, description="Collision resolve passes per substep [count].")
    edge_block_dim: Literal[64, 128, 256] = Field(128, description="GPU speed choice: threads per block of the edge "
                                                  "contact tests (fewer per block, more blocks per SM at 162 registers "
                                                  "per thread; the same result).")
    edge_max_registers: Literal[0, 128] = Field(0, description="GPU speed choice: a cap on the registers per thread of "
                                                "the edge contact tests (0: the compiler's choice, 165; 128: more warps "
                                                "per SM, spills to local memory; the same result).")
    incremental: bool = Field(True, description="After the first contact pass of a substep, test only the pairs with "
                              "a node that moved or took part in a hit since the last pass (the same result, fewer "
                              "tests; off: every pass tests every pair).")
    concurrent_contacts: bool = Field(True, description="CUDA only: the vertex and edge contact tests of each pass run "
                                      "on two streams at once (the same result; a GPU speed choice, on since the "
                                      "twenty-second session: fig1_full 37.8 -> 36.5 ms per frame on an H200).")
    candidate_lists: bool = Field(False, description="Keep the candidate pairs a contact pass finds in the BVH and "
                                  "read them in the later passes (also of later substeps) instead of walking it again, "
                                  "while no node moves more than list_margin beyond its sweep at the build (the same "
                                  "result; 4 x list_capacity bytes per cloth vertex and per cloth edge).")
    list_capacity: int = Field(64, ge=1, le=1024, description="Candidates kept per cloth vertex and per cloth edge with "
                               "candidate_lists [count]; a query with more makes the next pass walk the BVH again.")
    bvh_constructor: Literal["auto", "sah", "median", "lbvh"] = Field("auto", description="GPU speed choice: how the "
                                  "cloth triangle BVH is built once from the rest shape (auto: Warp's default, SAH on "
                                  "the CPU, LBVH on CUDA); the same pairs.")
    list_margin: float = Field(0.5, gt=0, le=10, description="Move allowed beyond the sweep at the lists' build before "
                               "they are built again, as a fraction of the largest collision thickness [-].")
    skip_unchanged_refits: bool = Field(False, description="GPU speed choice: refit a cloth triangle BVH only where "
                                        "one of its boxes changed since its last refit (the same BVHs; timed: no gain "
                                        "with static_test_in_iterations).")
    peel_first_iteration: bool = Field(True, description="GPU speed choice: the substep's first collision iteration "
                                       "runs ahead of the collision loop's conditional node (the loop is always armed "
                                       "then), one check of the loop's condition less per substep (bitwise the same).")
    static_test_in_iterations: bool = Field(True, description="The collision iterations also run the fail-safe's "
                                            "static edge-triangle test in their BVH walk, so the fail-safe's first "
                                            "pass tests only the pairs with a node that moved or was flagged, and "
                                            "is skipped where there is none (the same result, one BVH walk per edge "
                                            "less; needs incremental).")


class PorousSection(_Model):
    enabled: bool = Field(True, description="Porous liquid-cloth model (seed 2.3-2.7).")
    k_p: float = Field(16.8, ge=0, description="Virtual pressure coefficient k^p (eq 4) [-].")
    k_a: float = Field(0.5, ge=0, le=1, description="Absorption coefficient k^a [-].")
    k_d: float = Field(0.1, ge=0, le=1, description="Diffusion coefficient k^d (eq 8) [-].")
    s_max: float = Field(1.18, ge=1, le=2, description="Maximum saturation s_max [-].")
    cone_angle_deg: float = Field(80.0, gt=0, le=180, description="Emission cone angle theta [deg].")
    eta_d: float = Field(0.01, ge=0, le=1, description="Diffusion gravity bias eta^d [-].")
    epsilon: float = Field(1.0e-3, gt=0, description="Pore-flow epsilon (eq 5) [m/s^2].")
    diffusion_substeps: int = Field(0, ge=0, le=1000, description="Diffusion sub-steps n; 0 = automatic.")
    diffusion_interval: int = Field(1, ge=1, le=64, description="Substeps per diffusion step [count]: the diffusion "
                                    "(eqs 8-9) runs in every diffusion_interval-th substep for the time since the "
                                    "last one; 1 = every substep (the seed). Mass is conserved either way.")
    concurrent_diffusion: Optional[bool] = Field(None, description="GPU speed choice, the same results: each "
                                                 "substep's diffusion runs at the start of the next substep on a "
                                                 "second GPU stream, beside the liquid step; a frame's last one before "
                                                 "the frame is written. null (the default): on, unless "
                                                 "coupling.pore_pair_lists (true with them is an error).")
    drip_limit_frames: int = Field(3, ge=0, le=100, description="Frames new drips are density/velocity limited.")
    drip_max_speed: float = Field(2.0, gt=0, description="Speed cap of new drips [m/s].")


class CouplingSection(_Model):
    """Two-way liquid-cloth coupling (docs/wet_cloth.md): added-mass stabilisation."""

    added_mass: bool = Field(True, description="Added-mass stabilisation: cloth nodes move with the liquid "
                             "attached to them (needed for light cloth under heavy liquid).")
    tangential: float = Field(1.0, ge=0, le=1, description="Part of the attached liquid that also follows the "
                              "cloth's tangential motion [-] (1 = no-slip, 0 = along the normal only).")
    attach_depth: float = Field(2.0, gt=0, le=4, description="Liquid within attach_depth x particle_radius of "
                                "the cloth is fully attached [-] (fades to 0 at 4).")
    ccd_impulse: bool = Field(True, description="Momentum of particles stopped by the liquid-cloth CCD goes to "
                              "the cloth.")
    compliant_pores: bool = Field(True, description="The cloth gives way inside the liquid's pressure solve "
                                  "(added_mass.py A6): after every pressure iteration each cloth node takes the "
                                  "velocity its share of the liquid's push gives the node and the liquid attached "
                                  "to it, and the liquid sees the cloth moving so. Off: the liquid meets the cloth "
                                  "as a wall that holds still for the substep. Needs added_mass.")
    overlap_cloth_prep: bool = Field(True, description="CUDA only, a GPU speed choice with the same result: "
                                     "the work that reads only the cloth as it stands (the wet bonds' search, the "
                                     "meshes of the liquid-cloth CCD) runs on a second GPU stream beside the liquid "
                                     "step. Serial order only (ignored with concurrent_cloth).")
    side_after_lists: bool = Field(False, description="CUDA only, a GPU speed choice with the same result: the work "
                                   "beside the liquid step (the concurrent diffusion, the overlapped cloth preparation) "
                                   "starts after the liquid's neighbour lists, beside its pressure solves, instead of "
                                   "at the start of the substep, where it shares the GPU with the list builds.")
    concurrent_cloth: bool = Field(False, description="GPU speed choice that changes the coupling slightly: the "
                                   "cloth's step runs beside the liquid's on a second GPU stream, so the cloth takes "
                                   "the liquid's forces of the previous substep corrected by a prediction from the "
                                   "attached liquid (added_mass.py A5), and the liquid attached at the start of the "
                                   "substep. Off (default): the cloth steps after the liquid, with the forces of the "
                                   "same substep. The CPU gives the same results as the GPU either way.")
    cooperative_walks: Any = Field(
        "auto", description="GPU speed choice: the coupler's grid walks run with 32 lanes per particle or pore (the "
        "same sums in a fixed order; bitwise the same on the CPU), the walks over liquid particles over those near "
        "a pore only. auto (default): all of them on a GPU, none on the CPU; true: all; false: none (one thread per "
        "particle or pore).")

    pore_walk_lanes: Literal[0, 1, 2, 4, 8, 16, 32] = Field(8, description="GPU speed choice, with the cooperative walks: "
                                                            "0 = each per-pore walk (attached mass, pore flow, pore absorption, "
                                                            "diffusion) as one block of 32 lanes per pore; n = n lanes of a "
                                                            "warp per pore, several pores per block (warp shuffles sum the "
                                                            "lanes). The CPU runs one lane either way.")
    liquid_walk_lanes: Literal[0, 1, 2, 4, 8, 16, 32] = Field(8, description="GPU speed choice, with the cooperative "
                                                              "walks: 0 = the three walks over the liquid particles near a "
                                                              "pore (attachment, shared motion, absorption) as one block of "
                                                              "32 lanes per particle; n = n lanes of a warp per particle "
                                                              "(warp shuffles sum the lanes). The CPU runs one lane either way.")
    pore_pair_lists: bool = Field(False, description="GPU speed choice: the diffusion reads each pore's partners "
                                  "from Verlet lists (pores within h (1 + pore_pair_skin), rebuilt once a pore has "
                                  "moved more than half the skin) instead of walking the grid twice per sub-step; the "
                                  "same physics to float64 round-off. Measured slower on both Table 2 scenes (docs/performance.md): leave it off.")
    pore_pair_skin: float = Field(0.25, gt=0, le=2, description="Skin of the pore pair lists, as a fraction of the "
                                  "pore support h = 4 particle_radius [-].")
    max_pore_pairs: int = Field(64, ge=4, le=1024, description="Partners per pore in the pore pair lists [count]; a "
                                "pore with more is walked on the grid (exact).")

    @field_validator("cooperative_walks", mode="before")
    @classmethod
    def _coop_value(cls, v):
        if isinstance(v, bool) or v == "auto":
            return v
        raise ValueError(f"must be true, false or auto, got {v!r}")


class ClothAdhesionSection(_Model):
    """Wet cohesion (docs/wet_cohesion.md): soaked cloth sticks to cloth and colliders."""

    enabled: bool = Field(True, description="Wet adhesion and wet friction on/off.")
    max_pressure: float = Field(50.0, ge=0, le=1.0e6, description="Largest separation force per contact area of "
                                "soaked cloth [Pa] (0 to 1e6); scaled by wetness.")
    contact_distance: float = Field(0.002, ge=0, le=0.1, description="Gap beyond the collision thickness within "
                                    "which a wet bond forms [m] (0 to 0.1).")
    release_distance: float = Field(0.006, ge=0, le=0.5, description="Gap beyond which a wet bond lets go [m] "
                                    "(0 to 0.5, at least contact_distance).")
    saturation_threshold: float = Field(0.1, ge=0, lt=1, description="Saturation below which nothing sticks [-] "
                                        "(0 to < 1); full adhesion from saturation 1.")
    cloth_cloth: bool = Field(True, description="Bonds between cloth layers (needs collision.self_collision).")
    cloth_collider: bool = Field(True, description="Bonds between cloth and colliders.")
    friction_dry: Optional[float] = Field(None, ge=0, le=10, description="Friction coefficient of dry cloth "
                                          "contacts [-] (0 to 10); null = each cloth's material.friction.")
    friction_wet: Optional[float] = Field(0.8, ge=0, le=10, description="Friction coefficient of soaked cloth "
                                          "contacts (saturation >= 1) [-] (0 to 10); null = no wet friction.")
    normal_cosine: float = Field(0.7, ge=0, le=1, description="Cloth-cloth bonds need this |cos| between the offset "
                                 "and the triangle normal [-] (0 to 1).")

    @model_validator(mode="after")
    def _release(self):
        if self.release_distance < self.contact_distance:
            raise ValueError("release_distance must be >= contact_distance")
        return self


class VdbSection(_Model):
    enabled: Literal["auto", True, False] = Field("auto", description="Write VDB volumes (auto: when OpenVDB is installed).")
    voxel_size: float = Field(0.01, gt=0, le=10, description="Voxel edge [m].")
    band_width: float = Field(3.0, gt=0, le=100, description="Band around the cloth / level-set half width [voxels].")
    liquid_voxel_size: Optional[float] = Field(None, gt=0, le=10, description="Voxel edge of the liquid volumes [m]; default voxel_size.")


class OutputSection(_Model):
    dir: Optional[str] = Field(None, description="Output folder (relative to the working directory); default out/<shot>.")
    usd: bool = Field(True, description="Write the USD point cache.")
    states: bool = Field(True, description="Write compact per-frame states (for export-volumes and previews).")
    overlap: bool = Field(True, description="Write each frame's files on a writer thread while the next frame "
                                            "simulates (at most one frame in flight); false writes them in turn.")
    vdb: VdbSection = Field(default_factory=VdbSection)
    checkpoint_every: int = Field(10, ge=0, le=100000, description="Checkpoint every N frames; 0 = off [frames].")
    keep_checkpoints: int = Field(3, ge=1, le=1000, description="Checkpoints kept [count].")
    allow_absolute_paths: bool = Field(False, description="Allow an absolute output.dir.")

    @field_validator("dir")
    @classmethod
    def _dir_inside(cls, v):
        if v is not None:
            if not v.strip() or any(ord(ch) < 32 or ord(ch) == 127 for ch in v):
                raise ValueError("output.dir may not be blank or contain control characters")
            if ".." in Path(v).parts or ".." in Path(v.replace("\\", "/")).parts:
                raise ValueError("output.dir may not contain '..'")
        return v

    @model_validator(mode="after")
    def _dir_absolute(self):
        if self.dir is not None and (Path(self.dir).is_absolute() or self.dir.startswith(("\\", "~"))) \
                and not self.allow_absolute_paths:
            raise ValueError("output.dir is absolute; set output.allow_absolute_paths: true to allow it")
        return self


class ShotConfig(_Model):
    shot: ShotSection = Field(default_factory=ShotSection)
    world: WorldSection = Field(default_factory=WorldSection)
    liquid: LiquidSection = Field(default_factory=LiquidSection)
    sources: list[SourceCfg] = Field(default_factory=list)
    colliders: list[ColliderCfg] = Field(default_factory=list)
    cloths: list[ClothCfg] = Field(default_factory=list)
    cloth_solver: ClothSolverSection = Field(default_factory=ClothSolverSection)
    collision: CollisionSection = Field(default_factory=CollisionSection)
    porous: PorousSection = Field(default_factory=PorousSection)
    coupling: CouplingSection = Field(default_factory=CouplingSection)
    cloth_adhesion: ClothAdhesionSection = Field(default_factory=ClothAdhesionSection)
    output: OutputSection = Field(default_factory=OutputSection)

    _base_dir: str = PrivateAttr(".")
    _source_path: str = PrivateAttr("")

    @model_validator(mode="after")
    def _unique_names(self):
        for label, items in (("colliders", self.colliders), ("cloths", self.cloths)):
            names = [c.name for c in items]
            dup = {n for n in names if names.count(n) > 1}
            if dup:
                raise ValueError(f"{label} names must be unique (repeated: {', '.join(sorted(dup))})")
        return self

    # convenience -----------------------------------------------------------------------
    @property
    def frames(self) -> range:
        return range(self.shot.frame_start, self.shot.frame_end + 1)


# ======================================================================================
# Loading
# ======================================================================================
class _Layer:
    """One YAML layer: its data and a map key-path -> line number."""

    def __init__(self, name: str, data: dict, lines: dict):
        self.name, self.data, self.lines = name, data, lines


def _node_lines(node, path=(), out=None):
    out = {} if out is None else out
    if isinstance(node, yaml.MappingNode):
        for k, v in node.value:
            key = k.value if isinstance(k, yaml.ScalarNode) else str(k)
            out[path + (key,)] = k.start_mark.line + 1
            _node_lines(v, path + (key,), out)
    elif isinstance(node, yaml.SequenceNode):
        for i, v in enumerate(node.value):
            out[path + (i,)] = v.start_mark.line + 1
            _node_lines(v, path + (i,), out)
    return out


class _CountingLoader(yaml.SafeLoader):
    """SafeLoader that refuses alias bombs and huge scalars."""

    def __init__(self, stream, filename):
        super().__init__(stream)
        self._aliases = 0
        self._filename = filename

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            self._aliases += 1
            if self._aliases > MAX_ALIASES:
                raise ConfigError(f"more than {MAX_ALIASES} YAML aliases (refusing a possible alias bomb)", self._filename)
        node = super().compose_node(parent, index)
        if isinstance(node, yaml.ScalarNode) and len(node.value) > MAX_SCALAR_CHARS:
            raise ConfigError(f"a scalar of {len(node.value)} characters is too long (max {MAX_SCALAR_CHARS})",
                              self._filename, line=node.start_mark.line + 1)
        return node


def _count_nodes(node, limit=200_000):
    """Expanded size of a composed tree (aliases counted each time they are used)."""
    stack, n = [node], 0
    while stack:
        cur = stack.pop()
        n += 1
        if n > limit:
            return n
        if isinstance(cur, yaml.MappingNode):
            for k, v in cur.value:
                stack.append(v)
        elif isinstance(cur, yaml.SequenceNode):
            stack.extend(cur.value)
    return n


def read_yaml_layer(path: str | os.PathLike) -> _Layer:
    path = str(path)
    try:
        size = os.path.getsize(path)
    except OSError as e:
        raise ConfigError(f"cannot read config: {e.strerror}", path) from None
    if size > MAX_CONFIG_BYTES:
        raise ConfigError(f"config is {size} bytes; refusing files over {MAX_CONFIG_BYTES}", path)
    try:
        with open(path, "rb") as f:
            text = f.read().decode("utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"cannot read config: {e}", path) from None
    try:
        loader = _CountingLoader(text, path)
        try:
            node = loader.get_single_node()
            if node is not None and _count_nodes(node) >= 200_000:
                raise ConfigError("config expands to too many nodes (alias bomb?)", path)
            data = loader.construct_document(node) if node is not None else None
        finally:
            loader.dispose()
    except ConfigError:
        raise
    except yaml.MarkedYAMLError as e:
        line = e.problem_mark.line + 1 if e.problem_mark else None
        raise ConfigError(f"invalid YAML: {e.problem}", path, line=line) from None
    except (yaml.YAMLError, RecursionError) as e:
        raise ConfigError(f"invalid YAML: {e}", path) from None
    except (ValueError, TypeError, IndexError, KeyError, OverflowError, AttributeError) as e:
        # PyYAML's constructors raise these for malformed tagged scalars (`!!int ''`, `!!float x`)
        raise ConfigError(f"invalid YAML value: {type(e).__name__}: {e}", path) from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"top level must be a mapping, not {type(data).__name__}", path)
    return _Layer(path, data, _node_lines(node) if node is not None else {})


def _deep_merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def parse_override(text: str) -> tuple[tuple, Any]:
    if "=" not in text:
        raise ConfigError(f"override '{text}' must look like dotted.key=value", "--set")
    key, _, raw = text.partition("=")
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError(f"override '{text}' has an empty key", "--set")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except (yaml.YAMLError, RecursionError, ValueError, TypeError, IndexError, KeyError, OverflowError,
            AttributeError) as e:
        raise ConfigError(f"cannot parse value '{raw}': {e}", "--set", key) from None
    path = tuple(int(p) if p.isdigit() else p for p in key.split("."))
    return path, value


def _apply_override(data: dict, path: tuple, value, raw: str):
    cur = data
    for i, part in enumerate(path[:-1]):
        nxt = path[i + 1]
        if isinstance(cur, list):
            if not isinstance(part, int) or part >= len(cur):
                raise ConfigError(f"no list item {part}", "--set", ".".join(map(str, path)))
            cur = cur[part]
        else:
            if not isinstance(cur, dict):
                raise ConfigError("is not a mapping", "--set", ".".join(map(str, path[: i + 1])))
            if part not in cur or cur[part] is None:
                cur[part] = [] if isinstance(nxt, int) else {}
            cur = cur[part]
    last = path[-1]
    if isinstance(cur, list):
        if not isinstance(last, int) or last >= len(cur):
            raise ConfigError(f"no list item {last}", "--set", ".".join(map(str, path)))
        cur[last] = value
    elif isinstance(cur, dict):
        cur[last] = value
    else:
        raise ConfigError("is not a mapping", "--set", ".".join(map(str, path[:-1])))


def _loc_to_key(loc) -> tuple:
    out = []
    for part in loc:
        if isinstance(part, str) and part in ("box", "sphere", "nozzle", "plane", "usd") and out and isinstance(out[-1], int):
            continue  # discriminated-union tag inserted by pydantic
        if isinstance(part, str) and part.startswith("function-"):
            continue
        out.append(part)
    return tuple(out)


def _override_known(path: tuple, model=None) -> bool:
    """True if every key of an override path names a field of the schema."""
    import typing

    model = ShotConfig if model is None else model
    tp: Any = model
    for part in path:
        origin = typing.get_origin(tp)
        if origin is Annotated:
            tp = typing.get_args(tp)[0]
            origin = typing.get_origin(tp)
        if origin is Union or (origin is not None and str(origin) == "types.UnionType"):
            args = [a for a in typing.get_args(tp) if a is not type(None)]
            # a list-of-union element (sources/colliders): accept a key present in any member
            if isinstance(part, str) and all(isinstance(a, type) and issubclass(a, BaseModel) for a in args):
                hits = [a for a in args if part in a.model_fields]
                if not hits:
                    return False
                tp = hits[0].model_fields[part].annotation
                continue
            tp = args[0] if args else tp
            origin = typing.get_origin(tp)
        if isinstance(tp, type) and issubclass(tp, BaseModel):
            if not isinstance(part, str) or part not in tp.model_fields:
                return False
            tp = tp.model_fields[part].annotation
        elif origin in (list, tuple):
            if not isinstance(part, int):
                return False
            args = typing.get_args(tp)
            tp = args[0] if args else Any
        else:
            return False
    return True


def load_config(path: str | os.PathLike, overrides: list[str] | tuple = (), defaults: str | os.PathLike | None = None) -> ShotConfig:
    """Layer defaults < shot file < overrides, validate, and return the ShotConfig.

    The shot file's directory is remembered on the result (``cfg._base_dir``) so relative
    asset paths resolve against it.
    """
    layers = [read_yaml_layer(defaults or DEFAULTS_PATH), read_yaml_layer(path)]
    data = {}
    for layer in layers:
        data = _deep_merge(data, layer.data)
    override_paths = []
    for text in overrides:
        opath, value = parse_override(text)
        if not _override_known(opath):
            raise ConfigError("names no config field", "--set", ".".join(map(str, opath)))
        _apply_override(data, opath, value, text)
        override_paths.append(opath)
    try:
        cfg = ShotConfig.model_validate(data)
    except ValidationError as e:
        err = e.errors()[0]
        key = _loc_to_key(err["loc"])
        keystr = ".".join(map(str, key)) or "<top>"
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown key (no such field)"
        elif err["type"] == "missing":
            msg = "required key is missing"
        # which layer set it?
        for opath in reversed(override_paths):
            if key[: len(opath)] == opath:
                raise ConfigError(msg, "--set", keystr) from None
        for layer in reversed(layers):
            for n in range(len(key), 0, -1):
                if key[:n] in layer.lines:
                    raise ConfigError(msg, layer.name, keystr, layer.lines[key[:n]]) from None
        raise ConfigError(msg, str(path), keystr) from None
    cfg._base_dir = str(Path(path).resolve().parent)
    cfg._source_path = str(Path(path).resolve())
    return cfg


def base_dir(cfg: ShotConfig) -> Path:
    return Path(cfg._base_dir)


def resolved_yaml(cfg: ShotConfig) -> str:
    """The fully layered config as YAML (written beside the outputs)."""
    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)


def schema_markdown() -> str:
    """Reference tables of every config key (unit, default, bounds), generated from the schema."""
    import typing

    lines = []

    def fmt_default(f):
        from pydantic_core import PydanticUndefined

        if f.default is PydanticUndefined and f.default_factory is None:
            return "**required**"
        if f.default_factory is not None:
            try:
                v = f.default_factory()
            except TypeError:
                return ""
            if isinstance(v, BaseModel):
                return "(section)"
            return f"`{v!r}`"
        return f"`{f.default!r}`" if f.default is not None else "`null`"

    def bounds(f):
        out = []
        for m in f.metadata:
            for attr, sym in (("gt", ">"), ("ge", "≥"), ("lt", "<"), ("le", "≤")):
                v = getattr(m, attr, None)
                if v is not None:
                    out.append(f"{sym} {v}")
            if getattr(m, "pattern", None):
                out.append(f"matches `{m.pattern}`".replace("|", "\\|"))
        return ", ".join(out)

    def table(title, model, prefix):
        lines.append(f"\n### `{prefix}`" + (f" — {title}" if title else "") + "\n")
        lines.append("| key | default | bounds | description |")
        lines.append("|---|---|---|---|")
        nested = []
        for name, f in model.model_fields.items():
            ann = f.annotation
            inner = [a for a in typing.get_args(ann) if isinstance(a, type) and issubclass(a, BaseModel)]
            if isinstance(ann, type) and issubclass(ann, BaseModel):
                nested.append((name, ann))
            elif inner and typing.get_origin(ann) is Union:
                nested.append((name, inner[0]))
            desc = (f.description or "").replace("|", "\\|")
            lines.append(f"| `{name}` | {fmt_default(f)} | {bounds(f)} | {desc} |")
        for name, sub in nested:
            table("", sub, f"{prefix}.{name}")

    for sec, model in ShotConfig.model_fields.items():
        ann = model.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            table("", ann, sec)
    lines.append("\n### `sources[]` — one of\n")
    for m in (BoxSourceCfg, SphereSourceCfg, NozzleSourceCfg):
        table(f"type: {m.model_fields['type'].annotation.__args__[0]}", m, "sources[]")
    lines.append("\n### `colliders[]` — one of\n")
    for m in (PlaneColliderCfg, BoxColliderCfg, SphereColliderCfg, UsdColliderCfg):
        table(f"type: {m.model_fields['type'].annotation.__args__[0]}", m, "colliders[]")
    table("", ClothCfg, "cloths[]")
    for name, m in (("grid", GridClothCfg), ("usd", UsdRef), ("material", MaterialCfg), ("pins", PinsCfg)):
        table("", m, f"cloths[].{name}")
    return "\n".join(lines) + "\n"
