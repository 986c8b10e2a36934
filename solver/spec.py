"""Plain-data scene and parameter specs: the only thing the solver receives from outside.

`pipeline/` turns a validated shot config (pydantic) and `io/` turns USD assets into these
dataclasses; `solver/` never sees YAML, USD or files. Everything is SI (metres, kilograms,
seconds) in the solver frame, which is **Y-up** (gravity defaults to (0, -9.81, 0)); the
USD boundary (`wick.io`) converts units and up axis exactly once.

Arrays are NumPy (float32 / int32) on the host; the solver copies them to its device once,
at build time.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np


# --------------------------------------------------------------------------------------
# Liquid
# --------------------------------------------------------------------------------------
@dataclass
class LiquidParams:
    """DFSPH liquid parameters (Bender & Koschier 2017; Adams et al. 2007 mixed radii)."""

    particle_radius: float = 0.005
    """Nominal particle radius r0 [m]; spacing is 2 r0, support h0 = 4 r0."""
    rest_density: float = 1000.0
    """Rest density rho0 [kg/m^3]."""
    density_tolerance: float = 0.001
    """Constant-density solve: max average density error (fraction of rho0) [-]."""
    divergence_tolerance: float = 0.001
    """Divergence-free solve: max average density-change error per step (fraction of rho0) [-]."""
    min_density_iterations: int = 2
    max_density_iterations: int = 100
    min_divergence_iterations: int = 1
    max_divergence_iterations: int = 100
    density_particle_bound: float = 10.0
    """The constant-density solve also continues while one particle's density error exceeds this
    multiple of density_tolerance (0: the average alone, as in BK17) [-]: the few particles of an
    impact's contact layer are resolved, not averaged away."""
    divergence_particle_bound: float = 0.0
    """The same bound for the divergence-free solve, a multiple of divergence_tolerance [-];
    0 (default): the average alone, BK17's criterion (fourteenth session: in fig3_full's jet the
    bound of 10 took 9.4 divergence iterations per substep against 2.1 and saved the density solve
    3.2 of its 10.5; the frame was 5 % faster without it, H200)."""
    xsph_viscosity: float = 0.01
    """XSPH viscosity coefficient k^v (seed constant 0.01) [-]."""
    surface_tension: float = 0.05
    """Akinci 2013 cohesion coefficient gamma [-] (force scale per unit mass^2)."""
    adhesion: float = 0.05
    """Akinci 2013 adhesion coefficient beta toward boundary particles [-]."""
    capacity: int = 100_000
    """Maximum number of liquid particles held on the device (sources + drips) [count]."""
    mass_min_ratio: float = 0.1
    """m_f,min as a fraction of the nominal particle mass (seed 2.5 decision) [-]."""
    mass_max_ratio: float = 1.0
    """m_f,max as a fraction of the nominal particle mass [-]."""
    cfl_number: float = 0.4
    """CFL safety factor for the dt warning: dt <= cfl * 2 r0 / v_max [-]."""
    domain_min: Optional[tuple] = None
    """Optional kill box lower corner [m]; particles leaving it are removed (and counted)."""
    domain_max: Optional[tuple] = None
    """Optional kill box upper corner [m]."""
    reorder_interval: int = 10
    """Permute the particles into the spatial (Z-order of grid cells) order every this many
    substeps, for coherent memory reads in the neighbour loops (issue 7); 0 = never
    (docs/liquid.md) [substeps]."""
    max_fluid_neighbors: int = 64
    """Width of the fluid neighbour lists: most liquid neighbours one particle keeps (a
    particle at rest has ~30 within h = 4 r0; the lists cost 4 bytes x this x capacity);
    more are dropped and reported once per frame (RuntimeWarning) [count]."""
    max_boundary_neighbors: int = 48
    """Width of the boundary (collider + pore particle) neighbour lists [count]; as above."""
    solver_lanes: Any = "auto"
    """GPU speed choice: threads per particle in the DFSPH pressure iterations (the residual and
    pressure kernels of both solves; 1, 2, 4, 8 or "auto"): each gathers every lanes-th
    neighbour and warp shuffles add the lanes' sums (solver/lanes.py). 1 = one thread per
    particle; auto = 4, 2 or 1 by the capacity (lanes.device_lanes: 4 up to ~135k particles on an
    H100, 1 from ~270k); the CPU always uses 1 (bitwise the one-thread kernels)."""
    cooperative_lists: bool = False
    """GPU speed choice: build the neighbour lists with one block of 32 lanes per particle (lane
    l walks grid cell l; a scan over the lanes places their neighbours), the same lists in the
    same order (solver/neighbors.py build_neighbor_list_coop). Off: timed slower on an H100
    (docs/performance.md, sixth session: the neighbour search 5.9 -> 8.0 ms per frame, fig1_full)."""
    list_lanes: Any = 1
    """GPU speed choice: threads per particle building the fluid-fluid and fluid-boundary
    neighbour lists (1, 2, 4, 8 or "auto"; solver/neighbors.py build_neighbor_list_laned): each
    lane walks its own run of consecutive grid cells, counts, a scan over the lanes (warp
    shuffles) places its neighbours, a second walk writes them: the same lists in the same
    order, each thread's chain 2 x ceil(27 / lanes) cells long instead of 27. 1 = one thread per
    particle walking all 27 cells once (the default: 4 lanes timed slower on an H200, the
    neighbour search of fig1_full 4.3 -> 5.0 ms per frame, eighteenth session); auto = 8, 4, 2 or 1 by the
    capacity (lanes.device_lanes); on the CPU anything but 1 runs the laned kernel with one lane
    (the same lists)."""
    sorted_candidates: bool = True
    """GPU speed choice: the liquid and boundary grids keep each sorted slot's (x, h)
    (solver/neighbors.py UniformGrid sorted_points, 16 bytes per point), so the list builds read
    a candidate's position in slot order with one load and its index only when it is a
    neighbour, instead of the index and then the position (two dependent loads per candidate).
    The same lists in the same order (bitwise the same shot)."""
    row_walks: bool = True
    """GPU speed choice: the neighbour-list builds walk the 27 cells around a particle as 9 rows
    of 3 cells along x, a row inside one brick of 8 cells of neighbors.grid_hash as one range
    of the grid's sorted slots (two lookups instead of six, one loop); the same lists in the
    same order (the counting sort only; the radix sort of shot.deterministic walks cell by
    cell)."""
    boundary_near_flags: bool = False
    """GPU speed choice: the boundary grid is dilated (neighbors.UniformGrid dilate: a flag per
    bucket set around every boundary particle, 4 bytes per bucket), so a liquid particle with
    no boundary particle in its 27 cells reads one word instead of walking them to build its
    empty fluid-boundary list. The same lists."""
    fused_warm_start: bool = True
    """GPU speed choice: the divergence-free solve's warm start (its D_i, a pass over the
    neighbour lists) is summed in the densities' pass (dfsph.compute_density_alpha_warm_laned:
    one pass over the lists less per substep; each pair's kernel gradient serves both). Nothing
    moves between the two, so the same arithmetic. On since the twenty-fifth session (H200:
    fig1_full 33.85 → 33.62 ms per frame, the divergence solve's stage 1.54 → 1.34 ms)."""
    fused_normals: bool = False
    """GPU speed choice: the Akinci 2013 surface normals (with surface tension on) are summed in
    the divergence solve's warm-start increment (dfsph.apply_pressure_normals_laned), a pass over
    the lists that reads the same pairs, instead of a pass of their own before the non-pressure
    forces: the positions and densities they read do not change in the solve, so the same
    normals (bitwise on the CPU). Off until it is timed (twenty-fifth session)."""
    solve_unroll: int = 1
    """GPU speed choice: pressure iterations per pass of each DFSPH solve's device loop (1..4).
    With U > 1 the solve's first iteration runs ahead of the loop and each pass runs U, the
    U - 1 after the first gated on the loop flag (they do nothing once the solve has stopped),
    so a CUDA graph meets the loop's conditional node once per U iterations. The same
    iterations, bitwise the same solve; the cost is up to U - 1 empty iterations per solve."""
    fine_cells: bool = False
    """GPU speed choice: the liquid's and the boundary's grids have cells of half the largest
    support, and the neighbour-list builds walk the 125 cells around a particle (25 rows of 5
    along x) instead of the 27 cells of the support: about 0.58 of the candidates ((5/6)^3)
    in more, shorter slot ranges. The same neighbours; their order in a list follows the finer
    cells, so sums over a list may round differently (not bitwise the 27-cell shot)."""
    concurrent_lists: bool = True
    """CUDA only: the boundary particles' update (the pores copied in, their grid sorted) and
    the fluid-boundary neighbour lists on a second stream while the fluid grid is sorted and
    the fluid-fluid lists are built (a fork and a join inside the substep's graph; the same
    lists either way). A GPU speed choice, on: timed faster on an H100 (the neighbour search
    5.9 -> 4.4 ms per frame, fig1_full; docs/performance.md); the boundary's sort beside the
    fluid's since the twenty-second session."""

    @property
    def nominal_mass(self) -> float:
        """Mass of a particle of radius r0 at rest density on a cubic lattice [kg]."""
        return self.rest_density * (2.0 * self.particle_radius) ** 3


@dataclass
class BoxSource:
    """A block of liquid filled on a cubic lattice of spacing 2 r0 at `start_time` [s]."""

    lower: tuple
    """Lower corner [m]."""
    upper: tuple
    """Upper corner [m]."""
    velocity: tuple = (0.0, 0.0, 0.0)
    """Initial velocity [m/s]."""
    start_time: float = 0.0
    """Time at which the block appears [s]."""
    name: str = "box"


@dataclass
class SphereSource:
    """A ball of liquid (lattice points inside the sphere) appearing at `start_time` [s]."""

    center: tuple
    radius: float
    velocity: tuple = (0.0, 0.0, 0.0)
    start_time: float = 0.0
    name: str = "sphere"


@dataclass
class NozzleSource:
    """A circular nozzle emitting a stream of particles at `speed` along `direction`.

    Emission is deterministic: the nozzle disc is filled with a square lattice of spacing
    2 r0 (scaled to equal shares of the disc's area) and a new layer is emitted each time the
    stream has advanced by 2 r0, between
    `start_time` and `stop_time`. Delivered mass = rho0 * pi R^2 * speed * duration (within
    one layer).
    """

    origin: tuple
    """Centre of the nozzle disc [m]."""
    direction: tuple
    """Stream direction (normalised by the solver) [-]."""
    radius: float
    """Nozzle radius [m]."""
    speed: float
    """Inflow speed [m/s]."""
    start_time: float = 0.0
    stop_time: float = 1.0e9
    name: str = "nozzle"
    barrel_length: float | None = None
    """Length of the nozzle's barrel along the stream [m]; None: the support radius 4 r0,
    0: no barrel. The particles inside it leave every step at the nozzle velocity (the
    liquid behind a real nozzle pushes the stream; without it the stream's own pressure
    pushes the newest layers back onto the next ones and the jet breaks up at the nozzle,
    fourteenth session: in zero gravity the particles leaving a 3 m/s nozzle reached 5-7 m/s
    within 0.1 s)."""


# --------------------------------------------------------------------------------------
# Colliders
# --------------------------------------------------------------------------------------
@dataclass
class ColliderSpec:
    """A rigid or animated collider.

    kind: "plane" (point + normal, infinite), "box" (centre, half_extents, optional rotation),
    "sphere" (centre, radius) or "mesh" (vertices/triangles). Analytic shapes are also
    triangulated by the builder for boundary sampling and CCD. Animation, if any, comes as
    time samples: `transforms` (4x4 row-major world matrices, applied to the rest vertices,
    row-vector convention p' = p @ M[:3,:3] + M[3,:3] as in USD) or `points` (per-sample
    vertex positions, constant topology). The solver interpolates linearly in time.
    """

    name: str
    kind: str
    vertices: Optional[np.ndarray] = None
    """Rest vertex positions [m], shape [V, 3], float32 (mesh kind; filled for analytic kinds)."""
    triangles: Optional[np.ndarray] = None
    """Triangle vertex indices, shape [T, 3], int32."""
    center: tuple = (0.0, 0.0, 0.0)
    normal: tuple = (0.0, 1.0, 0.0)
    radius: float = 0.0
    half_extents: tuple = (0.0, 0.0, 0.0)
    sample_times: Optional[np.ndarray] = None
    """Time of each animation sample [s], shape [S], float64 (None = static)."""
    transforms: Optional[np.ndarray] = None
    """Per-sample world transforms, shape [S, 4, 4], float64 (row-vector convention)."""
    points: Optional[np.ndarray] = None
    """Per-sample vertex positions [m], shape [S, V, 3], float32."""
    friction: float = 0.3
    """Coulomb friction coefficient against cloth [-]."""
    thickness: float = 0.0
    """Extra contact offset for cloth [m]."""
    inside: bool = False
    """Box only: the free side is the inside (a tank); triangles are wound so normals point inward."""
    size: float = 10.0
    """Edge length of the square patch that triangulates an infinite plane [m]."""
    boundary_face: Optional[np.ndarray] = None
    """Akinci 2012 boundary samples: triangle of each sample, shape [B], int32 (filled by
    wick.io.sampling.prepare_scene at spacing 2 r0; positions follow the animated mesh)."""
    boundary_bary: Optional[np.ndarray] = None
    """Barycentric weights of each boundary sample, shape [B, 3], float32."""


# --------------------------------------------------------------------------------------
# Cloth
# --------------------------------------------------------------------------------------
@dataclass
class ClothMaterial:
    areal_density: float = 0.2
    """Solid mass per area [kg/m^2]."""
    stretch_stiffness: float = 1.0e3
    """In-plane (membrane) stiffness [N/m]: tension = stretch_stiffness x (stretch - 1) beyond the
    rest length (PD strain constraint, weight x rest area); woven cotton/linen ~1e3-1e5 N/m. The
    fabric is slack in compression down to compress_limit and never longer than stretch_limit."""
    shear_stiffness: float = 1.0e2
    """Weight of the shear part of the strain constraint [N/m] (used where the model separates it)."""
    bend_stiffness: float = 1.0e-3
    """PD bending-constraint weight [N m]."""
    damping: float = 0.01
    """Velocity damping per second [1/s]."""
    thickness: float = 0.002
    """Collision thickness (proximity distance) [m]."""
    friction: float = 0.3
    """Cloth-cloth and cloth-collider friction coefficient [-]."""
    stretch_limit: float = 1.1
    """Maximum principal stretch allowed by the strain constraint [-]."""
    compress_limit: float = 0.95
    """Minimum principal stretch allowed by the strain constraint [-]."""
    porosity: float = 0.5
    """Pore-space fraction 1 - Phi of the fabric [-] (seed eq 1)."""


@dataclass
class ClothSpec:
    name: str
    vertices: np.ndarray
    """Rest vertex positions in the solver frame [m], shape [V, 3], float32."""
    triangles: np.ndarray
    """Triangle indices, shape [T, 3], int32."""
    material: ClothMaterial = field(default_factory=ClothMaterial)
    pin_indices: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    """Pinned vertex indices, shape [P], int32."""
    pin_sample_times: Optional[np.ndarray] = None
    """Times of pin-target samples [s], shape [S] (None = pins stay at rest positions)."""
    pin_targets: Optional[np.ndarray] = None
    """Pin target positions [m], shape [S, P, 3], float32."""
    initial_velocity: tuple = (0.0, 0.0, 0.0)
    """Initial velocity of every vertex [m/s]."""
    initial_saturation: float = 0.0
    """Initial node saturation s_n (liquid pre-loaded into the cloth) [-]."""
    pore_face: Optional[np.ndarray] = None
    """Pore particles (seed 2.1): triangle of each sample, shape [P], int32 (filled by
    wick.io.sampling.prepare_scene at the liquid particle spacing)."""
    pore_bary: Optional[np.ndarray] = None
    """Barycentric weights w of each pore particle, shape [P, 3], float32."""
    source_path: str = ""
    """Where the cloth came from (USD file and prim path) for messages and output naming."""


# --------------------------------------------------------------------------------------
# Porous coupling (seed 2.3-2.7)
# --------------------------------------------------------------------------------------
@dataclass
class PorousParams:
    enabled: bool = True
    k_p: float = 16.8
    """Virtual pore pressure coefficient k^p (seed eq 4, §2.4) [-]."""
    k_a: float = 0.5
    """Absorption coefficient k^a in [0, 1] (seed §2.5 eq 4; no published value) [-]."""
    k_d: float = 0.1
    """Diffusion coefficient k^d in [0, 1] (seed eq 8) [-]."""
    s_max: float = 1.18
    """Maximum saturation s_max in [1, 2] (seed §2.5) [-]."""
    cone_angle_deg: float = 80.0
    """Emission cone half angle theta (seed §2.6) [deg]."""
    eta_d: float = 0.01
    """Gravity bias eta^d of diffusion (seed eq 8) [-]."""
    epsilon: float = 1.0e-3
    """epsilon of the pore-flow normalisation (seed eq 5) [m/s^2]."""
    diffusion_substeps: int = 0
    """Diffusion sub-steps n (seed §2.7); 0 = choose automatically so no node goes negative."""
    diffusion_interval: int = 1
    """Substeps per diffusion step [count]: the diffusion of eqs 8-9 runs in every
    diffusion_interval-th substep, for the time since the last one (interval x dt, in its own
    n sub-steps). 1 (the default): every substep, as the seed. Wicking is slow beside a
    substep (k^d 0.1), so 2-4 give the same spread for less work; mass is conserved either way."""
    concurrent_diffusion: Any = None
    """GPU speed choice, the same physics: the diffusion of a substep (eqs 8-9, and the wet
    weight it hands to the cloth) runs at the start of the next substep on a second CUDA stream,
    beside the pore placement, the liquid step and CCD pass 1, none of which reads or writes
    what it does; the attachment waits for it. Each frame's last one runs before the frame's
    checks and output, so every frame is bitwise the serial one (the CPU runs it the same way,
    in turn). None (the default): on, unless coupling.pore_pair_lists (whose conditional
    rebuild cannot run on a second stream; True with them is an error). On by default since the
    twenty-second session (fig1_full 39.3 -> 38.1 ms per frame, H200)."""
    drip_limit_frames: int = 3
    """Frames during which a new drip's density and velocity are limited (Solenthaler & Gross 2011)."""
    drip_max_speed: float = 2.0
    """Speed cap on new drips [m/s]."""


@dataclass
class CouplingParams:
    """Two-way liquid-cloth coupling (solver/coupling/added_mass.py, docs/wet_cloth.md)."""

    added_mass: bool = True
    """Added-mass stabilisation: each cloth node moves with the free liquid attached to it
    (PD inertia = node mass + attached liquid, forces unchanged; the attached liquid shares the
    node's velocity change). Off = the plain partitioned coupling, unstable for light cloth."""
    tangential: float = 1.0
    """tau in [0, 1]: the part of the attached liquid that also follows the cloth's tangential
    motion (1: liquid in contact moves with the cloth in every direction, no-slip; 0: along the
    cloth normal only, free slip) [-]."""
    attach_depth: float = 2.0
    """Liquid within attach_depth x r0 of the cloth's pore particles is fully attached; the
    attachment fades to zero at the edge of the kernel support (4 r0) [-]."""
    ccd_impulse: bool = True
    """The momentum the liquid-cloth CCD takes from a stopped particle goes to the cloth
    (by the barycentric weights of the hit point), so the CCD conserves momentum too."""
    compliant_pores: bool = True
    """(A6) of coupling/added_mass.py, serial order only: the cloth's pore particles yield
    inside the DFSPH pressure iterations. After every pressure increment each node takes the
    velocity change M'^-1 F dt of the reactions summed so far (M' the compound inertia of the
    cloth solve: node + absorbed + attached liquid) and its pores move with it, so the liquid
    is stopped by a cloth that gives way, as it will in its step, instead of by a wall that
    holds still for the substep (default since the twentieth session: fig1_full's impact kick
    halved, docs/wet_cloth.md). Off: the pores are a rigid wall within the liquid step (the
    partitioned scheme of (A1-A4) alone). Needs added_mass. With concurrent_cloth too (since the
    twenty-first session): it reads only the attachment of the substep's first part and the
    liquid's reactions, nothing the cloth step beside it writes."""
    overlap_cloth_prep: bool = True
    """CUDA only, serial order, a GPU speed choice: the substep's work that reads only the
    cloth as it stands (the wet bonds' search of adhesion_lin2014.prepare and the mesh of
    CCD pass 1, at the start of the substep; the mesh of CCD pass 2, after the cloth step)
    runs on a second CUDA stream beside the liquid step and beside (A3)'s share of the
    cloth's motion, instead of before them (Simulation._beside_liquid_parts). The same
    launches on the same inputs, so the same results; on the CPU they run in place."""
    side_after_lists: bool = False
    """CUDA graphs, serial order, a GPU speed choice: the work beside the liquid step (the
    concurrent diffusion, the overlapped cloth preparation) starts after the liquid's grids
    and neighbour lists, beside its DFSPH solves, instead of at the start of the substep
    beside the lists too (Simulation._beside_liquid_parts). The same launches on the same
    inputs, so the same results."""
    concurrent_cloth: bool = False
    """The cloth's step runs beside the liquid's (a second CUDA stream; Simulation.
    _concurrent_parts): the cloth takes the liquid's forces of the previous substep, corrected
    by a prediction from the attached liquid ((A5) of coupling/added_mass.py), and the liquid
    attached at the start of this one; CCD pass 1 tests against the cloth at the start of the
    substep and its momentum reaches the cloth one substep later (as pass 2's). Off:
    the serial order of docs/architecture.md, the cloth steps after the liquid with the
    liquid's forces of the same substep. On the CPU the parts run in turn (the same results)."""
    cooperative_walks: bool | str = "auto"
    liquid_walk_lanes: int = 8
    """With cooperative walks: 0 = the three walks over the liquid particles near a pore
    (attach, share motion, absorption) as one block of 32 lanes per particle; n = 1..32 = n lanes
    of a warp per particle, summed by warp shuffles (coupler._near_walk). 8 (default): fig1_full
    57.5 -> 56.1 ms per frame on an H100 against the tiled walks (sixteenth session)."""
    pore_walk_lanes: int = 8
    """With cooperative walks: 0 = the per-pore walks as one block of 32 lanes per pore
    (wp.launch_tiled + wp.tile_sum); n = 1..32 = n lanes of a warp per pore summed by warp
    shuffles (solver/lanes.py), several pores per block (coupler._pore_walk). 8 (default):
    fig1_full 59.5 -> 58.2 ms and fig3_full 115.9 -> 113.3 ms per frame on an H100 against the
    tiled walks (sixteenth session; 16 lanes 57.8 ms in fig1_full, 32 lanes 58.6 / 114.6)."""
    """GPU speed choice: the coupler's grid walks (attach, attached mass, share motion, pore
    flow, both absorption steps, diffusion demand and exchange) run with one block of 32 lanes
    per particle or pore, each lane walking some of the 27 cells, the lanes' sums added in a
    fixed order (wp.tile_sum). On the CPU the block is one lane: bitwise the same as off.
    The per-liquid-particle walks (attach, share motion, absorption) then visit only the
    particles whose 27 cells may hold a pore particle (neighbors.list_near), a block each.
    "auto" (default): all of them on a CUDA device, none on the CPU; True: all; False: none
    (one thread per query). Timed on an H100 (docs/performance.md)."""
    pore_pair_lists: bool = False
    """GPU speed choice: the diffusion (eqs 8-9) reads each pore's partners from a list of the
    pores within h (1 + pore_pair_skin), rebuilt only once some pore has moved more than
    pore_pair_skin h / 2 (Verlet lists), instead of walking the grid twice per diffusion
    sub-step. The partners are summed in ascending index order (the grid walk sums them in
    cell order): the same physics to float64 round-off, and a resumed shot repeats a
    continuous one bit for bit. Measured slower than the cooperative walks on both Table 2
    scenes (H100, ninth session: the lists rebuilt in most substeps of fig1_full, overflowing
    in fig3_full's folded curtain; docs/performance.md), so off."""
    pore_pair_skin: float = 0.25
    """Skin of the pore pair lists, a fraction of the pore support h [-]."""
    max_pore_pairs: int = 64
    """Partners per pore in the pair lists [count]; a pore with more is walked on the grid
    (exact), and `stats['pore_pair_overflow']` reports the largest count seen."""


@dataclass
class CollisionParams:
    self_collision: bool = True
    ccd: bool = True
    iterations: int = 4
    """Collision/CCD resolve passes per substep [count]."""
    edge_block_dim: int = 128
    """GPU speed choice: threads per block of the edge contact tests (256, 128 or 64). The
    kernel takes 162 registers per thread: with 256-thread blocks one block (8 warps) fits an
    SM, with 128 three (12 warps). The same result; only occupancy differs. 128: timed faster
    on an H100 (cloth collisions 16.9 -> 13.8 ms per frame, fig1_full; docs/performance.md)."""
    edge_max_registers: int = 0
    """GPU speed choice: 0 (the compiler's choice, 165 registers per thread) or 128, a cap on
    the edge contact kernel's registers (CUDA __maxnreg__, spills to local memory) for 16
    warps per SM instead of 12. The same code and results; timed on an H100 (seventh session):
    no measurable change, so off (docs/performance.md)."""
    incremental: bool = True
    """After the substep's first contact pass, test only the pairs with a dirty node: one
    whose end position changed since the last pass, or that was in a pair with a hit or a
    correction there (BridsonCollisions.dirty). A pair of clean nodes would repeat
    its last test bit for bit, which found nothing, so the result is exactly the same as
    testing everything (tests/test_cloth_collisions.py); the later collision iterations and
    the fail-safe passes only test where the cloth still moves. Off: every pass tests every pair."""
    concurrent_contacts: bool = True
    """CUDA only, a GPU speed choice: in each contact pass the vertex and the edge tests
    (vertex_contacts, edge_contacts: independent, they share only atomic sums) run on two
    streams at once (a fork and a join inside the pass's graph). On since the twenty-second
    session: fig1_full 37.84 -> 36.52 ms per frame on an H200 (every timed frame 0.6-2 ms
    lower; the sixth session had measured nothing on top of edge_block_dim 128 on an H100).
    A driver that refuses the fork inside a conditional body fails the capture, and the run
    steps eagerly with a warning."""
    candidate_lists: bool = False
    """Candidate lists: a contact pass keeps the candidates its BVH walks find (grown by
    2 x list_margin) for every cloth vertex and edge, and the later passes (the collision
    iterations after it, the fail-safe passes, the passes of the next substeps) read them
    instead of walking the BVH again, without refitting it, as long as no node's start or end
    position is more than list_margin beyond its sweep at the build (else that pass builds
    them again). The same
    pairs in the same order, so the same result (tests/test_cloth_collisions.py); costs
    4 x list_capacity bytes per cloth vertex and per cloth edge."""
    list_capacity: int = 64
    """Candidates kept per cloth vertex and per cloth edge [count]. A query with more makes
    the next pass build the lists again (the same result, slower: `list_overflows` in the
    cloth statistics)."""
    bvh_constructor: str = "auto"
    """GPU speed choice: how the cloth triangle BVH is built, once, from the rest shape (it is
    refit after): "auto" (Warp's default: SAH on the CPU, LBVH on CUDA), "sah", "median" or
    "lbvh". The same candidate pairs; on a GPU their order, and so the rounding of the
    averaged corrections, differs. Timed on an H100 (eighth session): SAH +0.3 ms per frame
    of fig1_full's collisions, -12 % per contact pass in fig3_full; auto stays."""
    list_margin: float = 0.5
    """Move allowed beyond the sweep at the lists' build before they are built again, as a
    fraction of the largest collision thickness [-]."""
    skip_unchanged_refits: bool = False
    """GPU speed choice: a cloth triangle BVH (the swept one and the dirty-triangle one) is
    refit only where one of its leaf boxes changed since its last refit (a stale flag raised
    by the box kernel, a conditional node in the graph; eager passes always refit). The same
    BVHs, so the same result. Off: it saved two refits of a resting fail-safe pass (−0.5 ms
    per frame of fig1_full, H100), but with static_test_in_iterations a resting substep has no
    fail-safe pass, and then its conditional nodes only cost (docs/performance.md, twelfth
    session)."""
    peel_first_iteration: bool = True
    """GPU speed choice: the substep's first collision iteration runs ahead of the collision
    loop's conditional node (the loop is always armed at a substep's start: record_passes), so
    in a CUDA graph the loop checks its condition once per iteration after the first instead
    of once more. The same iterations, bitwise the same result. On since the twenty-fifth
    session (H200: fig1_full 33.85 → 33.67 ms per frame)."""
    static_test_in_iterations: bool = True
    """The collision iterations' edge walk also runs the fail-safe's static edge-triangle test
    on the pairs it tests, and a hit flags its five nodes dirty, so the fail-safe's first pass
    tests only the pairs with a dirty node instead of walking the BVH again for every edge,
    and does not run at all where no node is dirty (arm_failsafe). Exactly the same fail-safe
    (a pair whose nodes are all clean repeats its last test, which found nothing); needs
    `incremental` and collision iterations."""


@dataclass
class ClothParams:
    pd_iterations: int = 20
    """Jacobi projective-dynamics iterations per substep [count]."""
    chebyshev_rho: float = 0.9
    """Spectral radius estimate for Chebyshev acceleration (Wang 2015) [-]."""
    jacobi_omega: float = 0.66
    """Under-relaxation of the Jacobi update [-]."""
    strain_limit_iterations: int = 16
    """Edge strain-limiting passes after the PD solve (Provot 1995) keeping edge lengths within
    [compress_limit, stretch_limit] x rest length; 0 = off [count]."""
    pd_split: bool = True
    """Each PD iteration as two launches (pd_local per constraint + pd_global per node) instead
    of one (pd_iteration). The same arithmetic either way; the split is faster on the GPU
    (fig1_full on an H100: cloth PD 14.5 -> 8.7 ms per frame, docs/performance.md)."""
    persistent_loops: bool = False
    """The PD iterations and the strain-limiting passes of a substep each in one persistent
    launch with grid barriers between the passes (solver/grid_barrier.py) instead of one launch
    per pass; the same arithmetic in the same order. Off: on an H100 it saved nothing in
    fig1_full (PD 7.98 -> 8.27 ms, strain limiting 2.56 -> 2.22 ms per frame; sixteenth session,
    docs/performance.md): the passes cost their work's latency, not their launches."""
    gather_lanes: Any = "auto"
    """GPU speed choice: threads per cloth node in the PD's global step and in the
    strain-limiting passes (1, 2, 4, 8, 16, 32 or "auto"; solver/lanes.py): the node's gather
    over its incident triangles, hinges or edges split over that many lanes of a warp, summed
    by warp shuffles. 1 = one thread per node; auto = 8, halved while the launch would exceed
    two waves of the GPU (lanes.device_lanes: 8 up to ~67k nodes on an H100); the CPU always
    uses 1 (bitwise the one-thread gather)."""
    node_block_dim: int = 256
    """GPU speed choice: threads per block (256, 128 or 64) of the launches over cloth nodes and
    constraints: pd_local, pd_global (pd_iteration), limit_strain_gather, find_bonds,
    solve_bonds, vertex_contacts, collide_colliders. A 14.6k-node cloth in blocks of 256 is 57
    blocks, less than one per SM of an H100 (132); in blocks of 64 it is 229, on every SM. The
    same result; only the scheduling differs."""


@dataclass
class AdhesionParams:
    """Wet cohesion (seed §III, its reference [6]: Lin 2014, saturation-driven adhesion).

    A cloth vertex within `contact_distance` (gap beyond the collision thickness) of a cloth
    triangle (its own cloth or another) or of a collider gets a bond that pulls it back into
    contact with a force of at most phi(s) x max_pressure x its area, phi(s) = clamp((s -
    saturation_threshold) / (1 - saturation_threshold), 0, 1) of the pair's saturation s: dry
    cloth never sticks. The bond lets go once the gap exceeds `release_distance`. Collisions and
    the fail-safe run after it, unchanged. The friction coefficient of cloth contacts goes
    linearly from `friction_dry` (s = 0) to `friction_wet` (s >= 1), and the adhesive pull adds
    to the normal load of the friction cone. See solver/cloth/adhesion_lin2014.py.
    """

    enabled: bool = True
    """Wet adhesion and wet friction on/off."""
    max_pressure: float = 50.0
    """Largest separation force per unit contact area of soaked cloth [Pa = N/m^2]: pulling
    two soaked sheets apart takes max_pressure x overlap area."""
    contact_distance: float = 0.002
    """Gap (beyond the collision thickness) within which a wet bond forms [m]."""
    release_distance: float = 0.006
    """Gap beyond which a wet bond lets go [m] (>= contact_distance)."""
    saturation_threshold: float = 0.1
    """Saturation below which nothing sticks [-]; full adhesion from s = 1."""
    cloth_cloth: bool = True
    """Bonds between cloth layers (self and other cloths; needs collision.self_collision)."""
    cloth_collider: bool = True
    """Bonds between cloth and colliders."""
    friction_dry: Optional[float] = None
    """Friction coefficient of dry cloth contacts [-] (None = each cloth's material.friction)."""
    friction_wet: Optional[float] = 0.8
    """Friction coefficient of soaked (s >= 1) cloth contacts [-] (None = no wet friction)."""
    normal_cosine: float = 0.7
    """Cloth-cloth bonds need |cos| >= this between the vertex offset and the triangle normal,
    so in-sheet neighbours never stick to each other [-]."""


@dataclass
class SceneSpec:
    """Everything the builder needs to make a Model."""

    gravity: tuple = (0.0, -9.81, 0.0)
    """Gravity in the solver frame [m/s^2]."""
    liquid: LiquidParams = field(default_factory=LiquidParams)
    sources: list = field(default_factory=list)
    """BoxSource | SphereSource | NozzleSource."""
    colliders: list = field(default_factory=list)
    """ColliderSpec."""
    cloths: list = field(default_factory=list)
    """ClothSpec."""
    cloth: ClothParams = field(default_factory=ClothParams)
    collision: CollisionParams = field(default_factory=CollisionParams)
    porous: PorousParams = field(default_factory=PorousParams)
    coupling: CouplingParams = field(default_factory=CouplingParams)
    """Two-way liquid-cloth coupling: added-mass stabilisation (solver/coupling/added_mass.py)."""
    adhesion: AdhesionParams = field(default_factory=AdhesionParams)
    """Wet cohesion: saturation-driven cloth adhesion and wet friction (solver/cloth/adhesion_lin2014.py)."""
    frame_dt: float = 1.0 / 24.0
    """Frame duration [s]."""
    substeps: int = 8
    """Fixed substeps per frame [count]; dt = frame_dt / substeps."""
    seed: int = 0
    """Random seed (jitter of sampled particles)."""
