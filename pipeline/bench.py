"""`wick bench`: GPU benchmarks of the seed scenes, with a peer timed in the same run.

    wick bench SCENE [SCENE ...] [--frames N] [--warmup W] [--scaling 0.5,1,2,4] [--json OUT]

SCENE is a shot config path or a name in configs/shots/ (fig1_full, fig3_full, ...).
For each scene: ms per frame and per substep (median, p10-p90), a per-stage breakdown
(CUDA events, no host sync inside a frame), DFSPH iteration counts and density error,
neighbour pairs evaluated per second, microseconds per liquid particle per frame, peak GPU
memory (and bytes per liquid particle), the card and the commit. The peer is Warp's own SPH
example (`warp.examples.core.example_sph` kernels `compute_density` + `get_acceleration`
on a `wp.HashGrid`), run on the same particle positions with a smoothing length giving the
same mean neighbour count; our pair throughput is printed as a ratio of the peer's.
`--scaling` times a liquid-only block in a tank at the given millions of particles.
This is a benchmark, not a test: it never runs in CI.
"""

from __future__ import annotations

import gc
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from wick.solver.build_options import fast_math_groups, lean_launch


def _scene_path(name: str) -> Path:
    p = Path(name)
    if p.exists():
        return p
    root = Path(__file__).resolve().parent.parent / "configs" / "shots"
    for cand in (root / name, root / f"{name}.yaml"):
        if cand.exists():
            return cand
    from .config import ConfigError

    raise ConfigError(f"no scene '{name}' (not a file, not in {root})", name)


def _commit() -> str:
    if os.environ.get("WICK_COMMIT"):
        return os.environ["WICK_COMMIT"]
    try:
        return subprocess.check_output(["git", "rev-parse", "--short", "HEAD"], text=True,
                                       cwd=Path(__file__).resolve().parent, stderr=subprocess.DEVNULL).strip()
    except Exception:
        return "unknown"


BUILDS_FILE = "wick_builds.json"
"""What `--precompile-cuda` built into a kernel cache: one entry per (commit, build setting,
deterministic mode, arch), so that a run on the GPU can say when its setting is not there."""


def build_setting(deterministic: bool = False) -> dict:
    """This process's kernel build setting: CUDA fast math groups, lean launches, deterministic mode."""
    return {"fast_math": sorted(fast_math_groups()), "lean_launch": lean_launch(), "deterministic": bool(deterministic)}


def _read_builds(cache_dir) -> list | None:
    """The entries of cache_dir/BUILDS_FILE, or None where there is no readable one."""
    f = Path(cache_dir) / BUILDS_FILE
    try:
        return json.loads(f.read_text()) if f.is_file() else None
    except Exception:
        return None


def _build_entry(deterministic: bool, arch: int) -> dict:
    """This process's BUILDS_FILE entry: its build setting, the commit and the CUDA arch."""
    return dict(build_setting(deterministic), commit=_commit(), arch=int(arch))


def record_build(cache_dir, arch: int, deterministic: bool) -> dict:
    """Add this process's build (commit, setting, arch) to cache_dir/BUILDS_FILE; returns the entry."""
    builds = _read_builds(cache_dir) or []
    entry = _build_entry(deterministic, arch)
    if entry not in builds:
        builds.append(entry)
    (Path(cache_dir) / BUILDS_FILE).write_text(json.dumps(builds, indent=1))
    return entry


def _describe_build(b: dict) -> str:
    """'commit fast math GROUPS [lean] [deterministic]' of a BUILDS_FILE entry."""
    return (f"{b.get('commit')} fast math {','.join(b.get('fast_math', [])) or 'off'}"
            f"{' lean' if b.get('lean_launch') else ''}{' deterministic' if b.get('deterministic') else ''}")


def missing_build_warning(cache_dir, deterministic: bool, arch: int = 90) -> str | None:
    """A warning when the kernel cache at cache_dir was precompiled (it has BUILDS_FILE) but not
    for this commit and build setting: the run will compile its kernels itself. None when it was,
    or when nothing says what the cache holds."""
    builds = _read_builds(cache_dir)
    if builds is None:
        return None
    want = _build_entry(deterministic, arch)
    if want in builds:
        return None
    have = "; ".join(_describe_build(b) for b in builds)
    return (f"wick bench: the kernel cache {cache_dir} was precompiled for [{have}], not for this run "
            f"({_describe_build(want)}): "
            "modules that differ are compiled here (about 2 minutes of a fresh machine)")


def _pct(a, q):
    return float(np.percentile(np.asarray(a, np.float64), q)) if len(a) else float("nan")


def _mempool_bytes(device, high: bool):
    """The mempool's high-water (high) or current use [bytes]; None without a mempool."""
    import warp as wp

    try:
        if wp.is_mempool_enabled(device):
            get = wp.get_mempool_used_mem_high if high else wp.get_mempool_used_mem_current
            return float(get(device))
    except Exception:
        pass
    return None


def _mem_used(device) -> float:
    """Peak device memory [bytes]: the mempool's high-water mark, else total - free (nan where unknown)."""
    m = _mempool_bytes(device, high=True)
    if m is not None:
        return m
    try:
        return float(device.total_memory - device.free_memory)
    except Exception:
        return float("nan")


CU_MEMPOOL_ATTR_USED_MEM_HIGH = 8
"""CUmemPool_attribute of the pool's high-water mark (CUDA driver API, cuda.h)."""


def _reset_mem_high(device) -> bool:
    """Reset the high-water mark of the device's default memory pool (the pool Warp allocates
    from and `wp.get_mempool_used_mem_high` reads) to the memory in use now, through the CUDA
    driver (cuMemPoolSetAttribute(USED_MEM_HIGH, 0): a high-water mark can only be reset), so
    that a run's peak is its own and not that of an earlier, larger run in the same process
    (`--repeat`, `--suite`). True when it took effect."""
    import ctypes

    import warp as wp

    try:
        if not device.is_cuda or not wp.is_mempool_enabled(device):
            return False
        cu = ctypes.CDLL("libcuda.so.1")
        cu_dev = ctypes.c_int()
        if cu.cuDeviceGet(ctypes.byref(cu_dev), ctypes.c_int(int(device.ordinal))) != 0:
            return False
        pool = ctypes.c_void_p()
        if cu.cuDeviceGetDefaultMemPool(ctypes.byref(pool), cu_dev) != 0:
            return False
        zero = ctypes.c_uint64(0)
        if cu.cuMemPoolSetAttribute(pool, ctypes.c_int(CU_MEMPOOL_ATTR_USED_MEM_HIGH), ctypes.byref(zero)) != 0:
            return False
        return wp.get_mempool_used_mem_high(device) <= wp.get_mempool_used_mem_current(device)
    except Exception:
        return False


def _mem_current(device) -> float:
    """Device memory in use now [bytes] (the mempool's current use; 0 where unknown)."""
    m = _mempool_bytes(device, high=False)
    return 0.0 if m is None else m


_count_within = None


def _ensure_count_kernel():
    """Build the neighbour-counting kernel on first use (keeps warp out of the CLI's import)."""
    global _count_within
    if _count_within is not None:
        return
    import warp as wp

    @wp.kernel(module="unique", enable_backward=False)
    def count_within(grid: wp.uint64, x: wp.array(dtype=wp.vec3), h: float, out: wp.array(dtype=wp.int32)):
        i = wp.tid()
        xi = x[i]
        c = int(0)
        q = wp.hash_grid_query(grid, xi, h)
        j = int(0)
        while wp.hash_grid_query_next(q, j):
            if j != i and wp.length(x[j] - xi) < h:
                c += 1
        out[i] = c

    _count_within = count_within


def _peer_mean_neighbors(grid, pts, h: float, counts, device) -> float:
    """Mean number of other points within h of each point (what example_sph's loops see)."""
    import warp as wp

    grid.build(pts, h)
    wp.launch(_count_within, dim=pts.shape[0], inputs=[grid.id, pts, h], outputs=[counts], device=device)
    return float(counts.numpy().mean())


def peer_module():
    """Warp's SPH example (the peer), compiled with the CUDA fast-math setting of our SPH
    kernels (`WICK_FAST_MATH` names `sph`), so that the pair-throughput ratio compares like with
    like (until the tenth session's last commits the peer was built without it)."""
    import warp as wp
    from warp.examples.core import example_sph as ex

    wp.set_module_options({"fast_math": "sph" in fast_math_groups()}, module=ex.__name__)
    return ex


def peer_pair_throughput(x: np.ndarray, mean_neighbors: float, device, repeats: int = 20) -> dict:
    """Time Warp's example_sph density + acceleration kernels on positions x [m], with the
    smoothing length bisected so that the peer sees our mean neighbour count."""
    import warp as wp

    ex = peer_module()
    _ensure_count_kernel()
    n = len(x)
    pts = wp.array(x.astype(np.float32), dtype=wp.vec3, device=device)
    # first guess from the bounding box: n_nb = rho_n 4/3 pi h^3; then bisect on the count
    lo, hi = x.min(axis=0), x.max(axis=0)
    vol = float(np.prod(np.maximum(hi - lo, 1e-6)))
    h0 = (3.0 * mean_neighbors * vol / (4.0 * math.pi * n)) ** (1.0 / 3.0)
    grid = wp.HashGrid(128, 128, 128, device=device)
    counts = wp.zeros(n, dtype=wp.int32, device=device)
    a, b = 0.05 * h0, 2.0 * h0
    while _peer_mean_neighbors(grid, pts, b, counts, device) < mean_neighbors and b < 1e3 * h0:
        b *= 2.0
    best = (float("inf"), b)
    for _ in range(24):
        h = 0.5 * (a + b)
        m = _peer_mean_neighbors(grid, pts, h, counts, device)
        best = min(best, (abs(m - mean_neighbors), h))
        if abs(m - mean_neighbors) <= 0.01 * mean_neighbors:
            break
        if m < mean_neighbors:
            a = h
        else:
            b = h
    # on a lattice the count jumps from shell to shell: the closest one found
    h = best[1]
    peer_neighbors = _peer_mean_neighbors(grid, pts, h, counts, device)
    grid = wp.HashGrid(128, 128, 128, device=device)
    v = wp.zeros(n, dtype=wp.vec3, device=device)
    rho = wp.zeros(n, dtype=float, device=device)
    acc = wp.zeros(n, dtype=wp.vec3, device=device)
    mass = 0.01 * h ** 3
    norm_d = (315.0 * mass) / (64.0 * np.pi * h ** 9)
    norm_p = (-45.0 * mass) / (np.pi * h ** 6)
    norm_v = (45.0 * 0.025 * mass) / (np.pi * h ** 6)

    def run_once():
        # the example's own per-step neighbour work: grid build, density, acceleration
        grid.build(pts, h)
        wp.launch(ex.compute_density, dim=n, inputs=[grid.id, pts, rho, norm_d, h], device=device)
        wp.launch(ex.get_acceleration, dim=n,
                  inputs=[grid.id, pts, v, rho, acc, 20.0, 1.0, -0.1, norm_p, norm_v, h], device=device)

    run_once()
    wp.synchronize_device(device)
    t0 = time.perf_counter()
    for _ in range(repeats):
        run_once()
    wp.synchronize_device(device)
    dt = (time.perf_counter() - t0) / repeats
    # pairs the peer evaluates per pass: its own measured neighbour count (within 1 % of ours)
    pairs = peer_neighbors * n
    return {"peer": "warp.examples.core.example_sph (compute_density + get_acceleration)",
            "peer_fast_math": bool(wp.get_module(ex.__name__).options.get("fast_math", False)),
            "smoothing_length_m": h, "mean_neighbors": peer_neighbors, "target_mean_neighbors": float(mean_neighbors),
            "ms_per_pass_pair": 1000 * dt, "pairs": pairs, "pairs_per_s": 2.0 * pairs / dt}


def kernel_timing(sim, frames: int = 1, top: int | None = None) -> list:
    """Per-kernel device time over `frames` eager frames: [(kernel, ms per frame, launches per
    frame)], largest first (all of them, or the `top` largest). On CUDA Warp's activity timing (`wp.timing_begin`, CUDA events
    around every launch) gives device times; on the CPU (synchronous launches) the host
    time of each `wp.launch`."""
    import time as _time
    from collections import defaultdict

    import warp as wp

    tot, cnt = defaultdict(float), defaultdict(int)
    graphs = sim.use_graphs
    sim.use_graphs = False  # kernel by kernel
    try:
        if sim.device.is_cuda:
            wp.synchronize_device(sim.device)
            wp.timing_begin(cuda_filter=wp.TIMING_KERNEL | wp.TIMING_KERNEL_BUILTIN | wp.TIMING_MEMCPY
                            | wp.TIMING_MEMSET)
            for _ in range(frames):
                sim.step_frame()
            for r in wp.timing_end():
                tot[r.name] += r.elapsed
                cnt[r.name] += 1
        else:
            orig, orig_tiled = wp.launch, wp.launch_tiled

            def wrap(launch):
                def timed(kernel, *a, **kw):
                    t0 = _time.perf_counter()
                    out = launch(kernel, *a, **kw)
                    name = getattr(kernel, "key", str(kernel))
                    tot[name] += 1000.0 * (_time.perf_counter() - t0)
                    cnt[name] += 1
                    return out
                return timed

            wp.launch, wp.launch_tiled = wrap(orig), wrap(orig_tiled)  # (the cooperative walks are tiled)
            try:
                for _ in range(frames):
                    sim.step_frame()
            finally:
                wp.launch, wp.launch_tiled = orig, orig_tiled
    finally:
        sim.use_graphs = graphs
    rows = sorted(((k, v / frames, cnt[k] / frames) for k, v in tot.items()), key=lambda r: -r[1])
    return rows if top is None else rows[:top]


def _time_output(sim, scene, cfg, frames: int = 3) -> dict:
    """Output stage, timed apart from the simulation: the frame's device->host copy
    (`sim.frame_state()`) and the USD frame layer the runner writes (`UsdCacheWriter.write_frame`,
    into a temporary folder), median ms over `frames` further frames."""
    import tempfile

    from .runner import _topologies

    state_ms, usd_ms = [], []
    writer = None
    with tempfile.TemporaryDirectory() as td:
        try:
            from wick.io.usd_out import UsdCacheWriter

            cloth_topo, col_topo = _topologies(sim, scene)
            writer = UsdCacheWriter(Path(td), cfg.shot.name, cfg.shot.fps, cfg.shot.frame_start, cfg.shot.frame_end,
                                    cfg.world.meters_per_unit, cfg.world.up_axis, cloth_topo, col_topo)
            writer.write_static()
        except Exception:  # no usd-core on this host: the device->host copy only
            writer = None
        for k in range(frames):
            sim.step_frame()
            t0 = time.perf_counter()
            state = sim.frame_state()
            state_ms.append(1000 * (time.perf_counter() - t0))
            if writer is not None:
                t0 = time.perf_counter()
                writer.write_frame(cfg.shot.frame_start + sim.frame_index, state)
                usd_ms.append(1000 * (time.perf_counter() - t0))
    return {"frame_state_ms": float(np.median(state_ms)) if state_ms else float("nan"),
            "usd_frame_ms": float(np.median(usd_ms)) if usd_ms else float("nan")}


def bench_scene(path: Path, frames: int, warmup: int, device: str, overrides=(), graphs: bool = True,
                kernels: int = 0) -> dict:
    import warp as wp

    from .config import load_config
    from .runner import apply_determinism
    from .scene_builder import build_scene

    cfg = load_config(path, list(overrides))
    # shot.deterministic (bitwise repeatable runs, for A/B timings of exact switches): Warp
    # takes the mode when a kernel module is created, so before the solver's modules are
    # imported; a process that already imported them keeps their mode (one run per process)
    apply_determinism(cfg)
    from wick.solver.profiler import SolveStatsAccumulator, StageProfiler
    from wick.solver.simulation import Simulation

    scene = build_scene(cfg)
    dev = wp.get_device(device)
    if dev.is_cuda and os.environ.get("WARP_CACHE_PATH"):
        warn = missing_build_warning(os.environ["WARP_CACHE_PATH"], bool(cfg.shot.deterministic),
                                     dev.arch if isinstance(getattr(dev, "arch", None), int) else 90)
        if warn:
            print(warn, file=sys.stderr, flush=True)
    # the run's own peak: what an earlier run of this process left is freed (or, if still held,
    # subtracted) and the pool's high-water mark is reset to what is in use now
    gc.collect()
    wp.synchronize_device(dev)
    mem_base = _mem_current(dev)
    mem_high_start = _mempool_bytes(dev, high=True)
    mem_exact = _reset_mem_high(dev) or (mem_high_start is None or mem_high_start <= mem_base)
    t_build = time.perf_counter()
    sim = Simulation(scene, device)
    sim.use_graphs = graphs
    sim.prime()
    build_s = time.perf_counter() - t_build
    # warm-up (kernel compilation, first frames)
    for _ in range(warmup):
        sim.step_frame()
    wp.synchronize_device(dev)
    solve_acc = SolveStatsAccumulator(sim.liquid)  # every timed substep, on the device
    if dev.is_cuda:  # its kernel's module is loaded now, not in the first timed frame
        wp.load_module(sys.modules[SolveStatsAccumulator.__module__], device=dev)
    sim.substep_hooks.append(solve_acc.record)
    cloth_stats = getattr(sim.cloth, "stats", None) if getattr(sim.cloth, "node_count", 0) else None
    cloth_before = {}
    if cloth_stats is not None:
        cloth_before = cloth_stats()  # starts the counters' window at the timed frames
    pipelined = bool(getattr(cfg.shot, "pipelined_frames", True))
    snaps = []  # pipelined: the cloth positions of each timed frame, for the self-intersection count
    crossings = None  # cloth self-intersections after each timed frame (read after its timing)
    counter_bytes = 0.0  # what the counter holds on the device: left out of the per-particle memory
    high_before = float("nan")  # the peak before the counter was allocated
    if getattr(sim.cloth, "node_count", 0) and getattr(sim.cloth, "tri_count", 0):
        from wick.solver.cloth.intersections import SelfIntersectionCounter

        high_before = _mem_used(dev)
        before = _mem_current(dev)
        crossings = SelfIntersectionCounter(sim.cloth.tri_indices, sim.cloth.edges, sim.cloth.node_count, dev)
        crossings.count(sim.cloth.x)  # (its BVH is built here, before the timed frames)
        if pipelined:  # (each timed frame's cloth, counted after the timed frames: below)
            snaps = [wp.empty_like(sim.cloth.x) for _ in range(frames)]
        wp.synchronize_device(dev)
        counter_bytes = max(0.0, _mem_current(dev) - before)
    timed_crossings = []
    frame_ms = []
    check_ms = []  # the per-frame host checks (end_frame, health, ledger) of each timed frame
    timed_counts = []  # liquid particles at the end of each timed frame (read after its timing)
    if pipelined:
        # as `wick run` steps (shot.pipelined_frames): each frame's checks read on the host while
        # the next frame simulates; a frame's time runs from the end of the last frame's checks
        # to the end of its own (the first from an idle GPU, the last with nothing queued
        # behind it). The cloth of each frame is kept (a device copy queued behind its
        # substeps) for the self-intersection count after the timed frames.

        def queue_frame(k):
            sim.advance_frame()
            e = sim.begin_frame_end()
            if snaps:
                wp.copy(snaps[k], sim.cloth.x)
            return e

        t_prev = time.perf_counter()
        end = queue_frame(0)
        for k in range(frames):
            ahead = k + 1 < frames
            if ahead:
                sim.advance_frame()  # frame k + 1 queued behind frame k's copies
            end.pending.wait()  # frame k done on the device
            t1 = time.perf_counter()
            sim.finish_frame_end(end)  # frame k's checks, while frame k + 1 runs
            t2 = time.perf_counter()
            frame_ms.append(1000 * (t2 - t_prev))
            check_ms.append(1000 * (t2 - t1))
            t_prev = t2
            timed_counts.append(int(end.host["liquid.count"][0]))
            if ahead:
                end = sim.begin_frame_end()
                if snaps:
                    wp.copy(snaps[k + 1], sim.cloth.x)
        wp.synchronize_device(dev)
        timed_crossings = [crossings.count(x) for x in snaps]
        del snaps
    else:
        for _ in range(frames):
            t0 = time.perf_counter()
            sim.advance_frame()
            wp.synchronize_device(dev)
            t1 = time.perf_counter()
            sim.end_frame_checks()  # = sim.step_frame(), with the substeps' end marked
            wp.synchronize_device(dev)
            t2 = time.perf_counter()
            frame_ms.append(1000 * (t2 - t0))
            check_ms.append(1000 * (t2 - t1))
            timed_counts.append(int(sim.liquid.active_count()))
            if crossings is not None:
                timed_crossings.append(crossings.count(sim.cloth.x))
    sim.substep_hooks.remove(solve_acc.record)
    timed_solves = solve_acc.read()
    timed_cloth = cloth_stats() if cloth_stats is not None else {}
    for k in ("list_builds", "list_reads", "list_overflows"):  # (cumulative counters: the timed frames' share)
        if k in timed_cloth:
            timed_cloth[k] -= cloth_before.get(k, 0)
    output = _time_output(sim, scene, cfg, frames=min(frames, 3))
    # profiled frames: per-stage times (from per-stage graphs on the GPU), iteration counts
    prof = StageProfiler(dev)
    sim.set_profiler(prof)
    stages = {}
    pairs = []
    prof_acc = SolveStatsAccumulator(sim.liquid)  # the profiled substeps' statistics, on the device
    sim.substep_hooks.append(prof_acc.record)
    nprof = max(2, min(frames, 5))
    prof_wall_ms = []
    prof_counts = []  # liquid particles of each profiled frame
    for _ in range(nprof):
        wp.synchronize_device(dev)
        t0 = time.perf_counter()
        prof.begin_frame()
        for _s in range(cfg.shot.substeps):
            sim.substep()  # no host read between substeps: the stages' times are undisturbed
        sim.frame_index += 1
        for k, v in prof.end_frame().items():
            stages.setdefault(k, []).append(v)
        prof_wall_ms.append(1000 * (time.perf_counter() - t0))  # end_frame synchronised
        n = sim.liquid.active_count()
        pairs.append(float(sim.liquid.n_neighbors.numpy()[:n].sum()) if n else 0.0)
        prof_counts.append(int(n))
    sim.substep_hooks.remove(prof_acc.record)
    sim.set_profiler(None)
    ps = prof_acc.read()
    n_end = int(sim.liquid.active_count())
    # the per-particle figures refer to the particles the timed frames simulated (the median of
    # their counts), not to what is left after the output and profiled frames that follow them
    n = int(np.median(timed_counts)) if timed_counts else n_end
    med = float(np.median(frame_ms))
    sub = cfg.shot.substeps
    stage_ms = {k: float(np.mean(v)) for k, v in stages.items()}
    liquid_ms = sum(v for k, v in stage_ms.items() if k.startswith("sph_"))
    # neighbour-loop passes per substep: alpha, normals, non-pressure, (1 + 2 it) per solve
    passes = 3 + (1 + 2 * ps["divergence_iterations_mean"]) + (1 + 2 * ps["density_iterations_mean"])
    mean_pairs = float(np.mean(pairs)) if pairs else 0.0
    pairs_per_s = mean_pairs * passes * sub / (liquid_ms / 1000.0) if liquid_ms > 0 else float("nan")
    mem = _mem_used(dev)
    if counter_bytes > 0.0:  # the simulation's peak without the counter (held from its creation on)
        mem = max(high_before, mem - counter_bytes) if math.isfinite(high_before) else mem - counter_bytes
    if math.isfinite(mem):
        mem = mem - mem_base  # (0 in a process's first run)
    out = {
        "scene": str(path), "card": dev.name if dev.is_cuda else "cpu", "device": str(dev), "commit": _commit(),
        "particles": int(n), "particles_timed": timed_counts, "particles_end": n_end, "cloth_nodes": int(sim.cloth.x.shape[0]) if getattr(sim.cloth, "x", None) is not None else 0,
        "pore_particles": int(getattr(sim.coupler, "pore_count", 0) or 0),
        "cuda_graphs": bool(graphs and dev.is_cuda), "substeps": sub, "frames_timed": frames, "warmup_frames": warmup, "build_s": build_s,
        "ms_per_frame_median": med, "ms_per_frame_p10": _pct(frame_ms, 10), "ms_per_frame_p90": _pct(frame_ms, 90),
        "ms_per_frame": [float(v) for v in frame_ms],
        "profiled_frame_ms_median": float(np.median(prof_wall_ms)),
        "check_ms_per_frame_median": float(np.median(check_ms)), "pipelined_frames": pipelined,
        "stage_sum_ms_per_frame": float(sum(stage_ms.values())),
        "ms_per_substep_median": med / sub,
        "stage_ms_per_frame": stage_ms,
        "divergence_iterations_mean": ps["divergence_iterations_mean"],
        "density_iterations_mean": ps["density_iterations_mean"],
        "density_error_mean": ps["density_error_mean"], "density_error_max": ps["density_error_max"],
        "divergence_error_mean": ps["divergence_error_mean"],
        "timed_frames_solves": timed_solves, "timed_frames_cloth": timed_cloth,
        "cloth_self_intersections": timed_crossings, "self_intersection_counter_bytes": counter_bytes,
        **build_setting(bool(cfg.shot.deterministic)),
        "coupling_pair_lists": sim.coupler.pair_stats(),
        "output": output,
        "neighbor_pairs_mean": mean_pairs, "neighbor_pairs_per_s": pairs_per_s,
        "us_per_particle_per_frame": 1000.0 * med / max(n, 1),
        "peak_gpu_mem_bytes": mem, "peak_gpu_mem_exact": bool(mem_exact), "gpu_mem_before_bytes": mem_base, "bytes_per_particle": mem / max(n, 1) if math.isfinite(mem) else float("nan"),
        "bytes_per_particle_end": mem / max(n_end, 1) if math.isfinite(mem) else float("nan"),
    }
    if kernels > 0:
        out["kernels_ms_per_frame"] = [{"kernel": k, "ms": ms, "launches": c} for k, ms, c in kernel_timing(sim, kernels)]
    n_now = int(sim.liquid.active_count())  # (after the eager kernel frames, if any)
    if n_now > 0 and dev.is_cuda:
        x = sim.liquid.x.numpy()[:n_now]
        # the peer's neighbour count: ours per particle, over the profiled frames
        nb_mean = float(np.mean([p / c for p, c in zip(pairs, prof_counts) if c > 0])) if pairs else 0.0
        peer = peer_pair_throughput(x, nb_mean, dev)
        out["peer"] = peer
        out["pair_throughput_ratio_vs_peer"] = pairs_per_s / peer["pairs_per_s"]
    return out


def determinism_check(path: Path, frames: int, device: str, overrides=(), second_eager: bool = False) -> dict:
    """Run a scene twice on one device; report the largest run-to-run position difference.

    On the CPU runs are bitwise identical (tests/test_reliability_runtime.py); on the GPU
    float atomics (listed in docs/reliability.md) sum in a different order each run, unless
    `shot.deterministic` is on. With `second_eager` the second run launches every kernel
    eagerly (no CUDA graphs): with deterministic atomics, identical runs show that the graph
    records exactly the eager substep.
    """
    from wick.solver.simulation import Simulation

    from .config import load_config
    from .scene_builder import build_scene

    from .runner import apply_determinism

    cfg = load_config(path, list(overrides))
    apply_determinism(cfg)
    runs = []
    for k in range(2):
        sim = Simulation(build_scene(cfg), device)
        sim.use_graphs = not (second_eager and k == 1)
        sim.prime()
        per_frame = []
        for _f in range(frames):
            sim.step_frame()
            st = sim.frame_state()
            per_frame.append(st)
        runs.append(per_frame)
    out = {"scene": str(path), "frames": frames, "device": str(device), "second_run_eager": bool(second_eager),
           "deterministic": bool(cfg.shot.deterministic), "max_abs_dx_liquid_m": [],
           "max_abs_dx_cloth_m": [], "particle_count_equal": []}
    for a, b in zip(*runs):
        n = min(len(a["liquid_x"]), len(b["liquid_x"]))
        out["particle_count_equal"].append(len(a["liquid_x"]) == len(b["liquid_x"]))
        if n:
            ia, ib = np.argsort(a["liquid_ids"][:n]), np.argsort(b["liquid_ids"][:n])
            out["max_abs_dx_liquid_m"].append(float(np.abs(a["liquid_x"][ia] - b["liquid_x"][ib]).max()))
        else:
            out["max_abs_dx_liquid_m"].append(0.0)
        dc = [float(np.abs(a[k] - b[k]).max()) for k in a if k.startswith("cloth_") and k.endswith("_points")]
        out["max_abs_dx_cloth_m"].append(max(dc) if dc else 0.0)
    return out


SCALING_LAYERS = 15
"""Height of the dam-break block in particle layers (0.15 m at r0 = 5 mm) at every size [count]."""
SCALING_SUBSTEPS = 30
"""Substeps per 1/30 s frame of the dam breaks [count], dt = 1.11 ms. The front of a dam break
of height H runs at 2 sqrt(g H) (Ritter) = 2.4 m/s for H = 0.15 m; CFL 0.4 at 1 cm spacing
allows 3.6 m/s at this dt. A thin jet at the toe of the collapse reaches ~5.5 m/s in the
first frames (measured on the CPU at 30k particles), CFL 0.6 there: the liquid's CFL warning
fires for it, the solve stays within its 0.1 % density error."""


def scaling_config(millions: float, tmp: Path) -> Path:
    """A liquid-only dam break of ~millions*1e6 particles: a block SCALING_LAYERS particles
    high (0.15 m), square in plan, at one end of a tank twice its length. Every size has the
    same height, so the same speeds and the same CFL-safe substep count (SCALING_SUBSTEPS): the
    time per frame can be compared across sizes. (Until the sixth session the block was a
    cube at 10 substeps: the 4 M cube, 1.6 m high, fell at up to 5 m/s, four times past the
    CFL estimate, and blew up at its 11th frame.)"""
    r0 = 0.005
    layers = SCALING_LAYERS
    n = max(1, int(round((millions * 1e6 / layers) ** 0.5)))
    side = n * 2 * r0
    height = layers * 2 * r0
    count = n * n * layers
    text = f"""
shot: {{name: scale_{millions:g}M, fps: 30, frame_start: 1001, frame_end: 1100, substeps: {SCALING_SUBSTEPS}}}
liquid: {{particle_radius: {r0}, capacity: {int(count * 1.05) + 16}}}
sources:
  - {{type: box, name: block, lower: [0.0, 0.0, 0.0], upper: [{side:.6f}, {height:.6f}, {side:.6f}]}}
colliders:
  - {{type: box, name: tank, center: [{side:.6f}, {1.5 * height:.6f}, {side / 2:.6f}],
     half_extents: [{side + 4 * r0:.6f}, {1.5 * height + 4 * r0:.6f}, {side / 2 + 4 * r0:.6f}], inside: true}}
"""
    p = tmp / f"scale_{millions:g}M.yaml"
    p.write_text(text)
    return p


def _print(res: dict):
    print(f"\n== {res['scene']}  on {res['card']}  (commit {res['commit']}, "
          f"{'CUDA graphs' if res.get('cuda_graphs') else 'eager'})")
    print(f"  particles {res['particles']}, cloth nodes {res['cloth_nodes']}, pores {res['pore_particles']}, "
          f"substeps {res['substeps']}")
    print(f"  ms/frame median {res['ms_per_frame_median']:.2f} (p10 {res['ms_per_frame_p10']:.2f}, "
          f"p90 {res['ms_per_frame_p90']:.2f}); ms/substep {res['ms_per_substep_median']:.3f}")
    if res.get("ms_per_frame"):
        print("  each timed frame (ms): " + " ".join(f"{v:.1f}" for v in res["ms_per_frame"]))
    if res.get("profiled_frame_ms_median") is not None:
        checks = ("per-frame host checks (beside the next frame: shot.pipelined_frames)"
                  if res.get("pipelined_frames") else "of which the per-frame host checks")
        print(f"  {checks}: {res['check_ms_per_frame_median']:.2f} ms/frame; later profiled "
              f"frames (one graph per stage): wall {res['profiled_frame_ms_median']:.2f} ms/frame, stages sum "
              f"{res['stage_sum_ms_per_frame']:.2f}")
    print(f"  DFSPH iterations: divergence {res['divergence_iterations_mean']:.1f}, density "
          f"{res['density_iterations_mean']:.1f}; density error mean {100 * res['density_error_mean']:.3f} % "
          f"max {100 * res['density_error_max']:.3f} %")
    ts = res.get("timed_frames_solves")
    if ts and ts.get("substeps"):
        print(f"  every timed substep ({ts['substeps']}): density error mean {100 * ts['density_error_mean']:.3f} % "
              f"max {100 * ts['density_error_max']:.3f} %; iterations div {ts['divergence_iterations_mean']:.1f} "
              f"dens {ts['density_iterations_mean']:.1f}")
    o = res.get("output")
    if o:
        print(f"  output (not in ms/frame): frame_state device->host {o['frame_state_ms']:.1f} ms, "
              f"USD frame layer {o['usd_frame_ms']:.1f} ms")
    if res.get("cloth_self_intersections"):
        print("  cloth self-intersections (crossing edge-triangle pairs) after each timed frame: "
              + " ".join(str(v) for v in res["cloth_self_intersections"]))
    if res.get("fast_math") is not None:
        print(f"  CUDA fast math (WICK_FAST_MATH): {', '.join(res['fast_math']) or 'off'}; lean launches "
              f"(WICK_LEAN_LAUNCH): {'on' if res.get('lean_launch') else 'off'}")
    tc = res.get("timed_frames_cloth")
    if tc:
        print("  cloth per substep: PD {pd_iterations}, strain-limit passes {strain_limit_passes}, collision iterations "
              "mean {collision_iterations_mean:.2f} max {collision_iterations_max} (at cap {collision_iterations_at_cap}), "
              "fail-safe passes mean {failsafe_passes_mean:.2f} max {failsafe_passes_max}".format(
                  **{k: tc.get(k, 0) for k in ("pd_iterations", "strain_limit_passes", "collision_iterations_mean",
                                              "collision_iterations_max", "collision_iterations_at_cap",
                                              "failsafe_passes_mean", "failsafe_passes_max")}))
        if "list_builds" in tc:
            print(f"  candidate lists, contact passes of the timed frames: {tc['list_builds']} built them, "
                  f"{tc['list_reads']} read them, {tc['list_overflows']} overflowed one")
    print(f"  {res['us_per_particle_per_frame']:.3f} us/particle/frame; neighbour pairs/s "
          f"{res['neighbor_pairs_per_s']:.3e}; peak GPU mem {res['peak_gpu_mem_bytes'] / 2**20:.1f} MiB "
          f"({res['bytes_per_particle']:.0f} B/particle)"
          + ("" if res.get("peak_gpu_mem_exact", True) else
             "; an upper bound: the pool's high-water mark of an earlier run in this process could not be reset"))
    if "peer" in res:
        print(f"  peer {res['peer']['peer']}: {res['peer']['pairs_per_s']:.3e} pairs/s -> ratio "
              f"{res['pair_throughput_ratio_vs_peer']:.2f}x")
    if res.get("kernels_ms_per_frame"):
        ks = res["kernels_ms_per_frame"]
        print(f"  kernels (eager, ms/frame, launches/frame; the 30 largest of {len(ks)}, all in the JSON): "
              + ", ".join(f"{r['kernel']} {r['ms']:.2f} ({r['launches']:.0f})" for r in ks[:30]))
    print("  stages (ms/frame): " + ", ".join(f"{k} {v:.2f}" for k, v in sorted(res["stage_ms_per_frame"].items(),
                                                                              key=lambda kv: -kv[1])))


FIFTH_SESSION = ("coupling.cooperative_walks=false", "liquid.concurrent_lists=false", "collision.edge_block_dim=256")
"""The three GPU switches made defaults in the sixth session, back at their old values."""

CONTACT_WARMUP = {"fig1_full": 8, "fig3_full": 30}
"""Warm-up frames that bring a Table 2 scene into contact: fig1_full's water reaches the cloth
at frame 6, fig3_full's jet has injected all 405,880 particles by frame 28."""


def _in_contact(tag: str, scene: str, *overrides: str) -> tuple:
    """A suite row timing `scene` in contact with config `overrides`: CUDA graphs, 12 frames,
    no eager kernel table."""
    return (tag, [scene], True, CONTACT_WARMUP[scene], 12, tuple(overrides), 0)


SUITE = (
    # (tag, scenes or scaling sizes, graphs, warmup, frames, overrides, kernels)
    ("scene", ["fig1_full"], True, CONTACT_WARMUP["fig1_full"], 12, (), 1),
    ("scene", ["fig3_full"], True, CONTACT_WARMUP["fig3_full"], 12, (), 1),
    ("scene (eager launches)", ["fig1_full"], False, CONTACT_WARMUP["fig1_full"], 4, (), 0),
    # the PD iterations and the strain-limit passes each in one persistent launch
    # (cloth_solver.persistent_loops, sixteenth session: no faster, off), and the PD iteration
    # as one fused launch (cloth_solver.pd_split off)
    _in_contact("scene (persistent loops)", "fig1_full", "cloth_solver.persistent_loops=true"),
    _in_contact("scene (PD fused)", "fig1_full", "cloth_solver.pd_split=false"),
    # the lanes of the sixteenth session, each back at one thread (or one block) per item:
    # the cloth's PD and strain-limiting gathers, the DFSPH pressure iterations, the per-pore walks
    _in_contact("scene (one-lane cloth gathers)", "fig1_full", "cloth_solver.gather_lanes=1"),
    _in_contact("scene (one-lane pressure iterations)", "fig1_full", "liquid.solver_lanes=1"),
    _in_contact("scene (tiled pore walks)", "fig1_full", "coupling.pore_walk_lanes=0"),
    _in_contact("scene (tiled pore walks)", "fig3_full", "coupling.pore_walk_lanes=0"),
    _in_contact("scene (tiled liquid walks)", "fig1_full", "coupling.liquid_walk_lanes=0"),
    # the cloth's step beside the liquid's on a second stream, with the liquid's forces one
    # substep late (coupling.concurrent_cloth, seventeenth session; off)
    _in_contact("scene (concurrent cloth)", "fig1_full", "coupling.concurrent_cloth=true"),
    _in_contact("scene (concurrent cloth)", "fig3_full", "coupling.concurrent_cloth=true"),
    # the cloth's pores as a rigid wall within the liquid step (coupling.compliant_pores off; on
    # by default since the twentieth session: (A6), the impact's kick halved, one launch per
    # pressure iteration)
    _in_contact("scene (rigid pores)", "fig1_full", "coupling.compliant_pores=false"),
    _in_contact("scene (rigid pores)", "fig3_full", "coupling.compliant_pores=false"),
    # fig1_full at its old 20 substeps (16 since the twenty-first session: the whole shot
    # compared, docs/performance.md)
    _in_contact("scene (20 substeps)", "fig1_full", "shot.substeps=20"),
    # the work that reads only the cloth as it stands (the wet bonds' search, the CCD meshes)
    # in line instead of beside the liquid step (coupling.overlap_cloth_prep off; on by
    # default since the twenty-first session)
    _in_contact("scene (cloth prep in line)", "fig1_full", "coupling.overlap_cloth_prep=false"),
    _in_contact("scene (cloth prep in line)", "fig3_full", "coupling.overlap_cloth_prep=false"),
    # each substep's diffusion in line instead of beside the next liquid step
    # (porous.concurrent_diffusion off; seventeenth session, the same frames bitwise on the
    # CPU; on by default since the twenty-second session)
    _in_contact("scene (diffusion in line)", "fig1_full", "porous.concurrent_diffusion=false"),
    _in_contact("scene (diffusion in line)", "fig3_full", "porous.concurrent_diffusion=false"),
    # the twenty-third session's defaults, each turned back: each frame checked on the host
    # before the next is queued (shot.pipelined_frames off), the list builds reading each
    # candidate's index before its position (liquid.sorted_candidates off)
    _in_contact("scene (frames in turn)", "fig1_full", "shot.pipelined_frames=false"),
    _in_contact("scene (unsorted candidates)", "fig1_full", "liquid.sorted_candidates=false"),
    # the twenty-fourth session's row walks turned back: the list builds walk cell by cell
    # (liquid.row_walks off)
    _in_contact("scene (cell walks)", "fig1_full", "liquid.row_walks=false"),
    # the boundary grid dilated, so far queries skip their walk (liquid.boundary_near_flags, off)
    _in_contact("scene (boundary near flags)", "fig1_full", "liquid.boundary_near_flags=true"),
    # the work beside the liquid step started after its lists, beside its solves
    # (coupling.side_after_lists, off)
    _in_contact("scene (side after lists)", "fig1_full", "coupling.side_after_lists=true"),
    # the liquid's and the boundary's grids in cells of half the support, the lists over the
    # 125 cells around a particle (liquid.fine_cells, twenty-fifth session: slower on an H200, off)
    _in_contact("scene (fine cells)", "fig1_full", "liquid.fine_cells=true"),
    _in_contact("scene (fine cells)", "fig3_full", "liquid.fine_cells=true"),
    # two pressure iterations per pass of the DFSPH loops, the second gated (liquid.solve_unroll,
    # twenty-fifth session: no gain on an H200, off)
    _in_contact("scene (unrolled solves)", "fig1_full", "liquid.solve_unroll=2"),
    # the divergence solve's warm start in a pass of its own again (liquid.fused_warm_start, on
    # since the twenty-fifth session)
    _in_contact("scene (warm start apart)", "fig1_full", "liquid.fused_warm_start=false"),
    # the first collision iteration inside its loop again (collision.peel_first_iteration, on
    # since the twenty-fifth session)
    _in_contact("scene (collision loop unpeeled)", "fig1_full", "collision.peel_first_iteration=false"),
    # the surface normals in the divergence solve's warm-start pass (liquid.fused_normals, off until timed)
    _in_contact("scene (fused normals)", "fig1_full", "liquid.fused_normals=true"),
    # the GPU speed switches, each against its default, on fig1_full (timed on an H100 in the
    # sixth session: the cooperative per-pore walks, the concurrent lists and edge blocks of
    # 128 were faster and are the defaults; docs/performance.md)
    # (since the thirteenth session `auto` = `true`: every walk cooperative, the liquid walks
    # over the particles near a pore only)
    _in_contact("scene (walks one thread each)", "fig1_full", "coupling.cooperative_walks=false"),
    _in_contact("scene (walks one thread each)", "fig3_full", "coupling.cooperative_walks=false"),
    _in_contact("scene (cooperative lists)", "fig1_full", "liquid.cooperative_lists=true"),
    # the neighbour lists built with lanes of a warp per particle (liquid.list_lanes,
    # eighteenth session; the same lists; off)
    _in_contact("scene (laned lists)", "fig1_full", "liquid.list_lanes=4"),
    _in_contact("scene (laned lists)", "fig3_full", "liquid.list_lanes=2"),
    _in_contact("scene (lists in series)", "fig1_full", "liquid.concurrent_lists=false"),
    _in_contact("scene (contacts in series)", "fig1_full", "collision.concurrent_contacts=false"),
    _in_contact("scene (edge blocks of 256)", "fig1_full", "collision.edge_block_dim=256"),
    # cloth node and constraint launches in smaller blocks (cloth_solver.node_block_dim; timed
    # on an H200 in the seventh session: no change, 256 stays)
    _in_contact("scene (node blocks of 64)", "fig1_full", "cloth_solver.node_block_dim=64"),
    _in_contact("scene (node blocks of 128)", "fig1_full", "cloth_solver.node_block_dim=128"),
    # every contact pass tests every pair (collision.incremental off; timed on an H100 in the
    # seventh session: the incremental passes are the default)
    _in_contact("scene (full contact passes)", "fig1_full", "collision.incremental=false"),
    _in_contact("scene (full contact passes)", "fig3_full", "collision.incremental=false"),
    # the contact passes read candidate lists kept from the pass that built them
    # (collision.candidate_lists, eighth session)
    _in_contact("scene (candidate lists)", "fig1_full", "collision.candidate_lists=true"),
    _in_contact("scene (candidate lists)", "fig3_full", "collision.candidate_lists=true"),
    # a cloth BVH refit only where one of its boxes changed (collision.skip_unchanged_refits,
    # eleventh session; timed in the twelfth: no gain once a clean fail-safe is skipped)
    _in_contact("scene (skip unchanged refits)", "fig1_full", "collision.skip_unchanged_refits=true"),
    _in_contact("scene (skip unchanged refits)", "fig3_full", "collision.skip_unchanged_refits=true"),
    # the fail-safe's first pass walks the BVH for every edge again (the static test out of the
    # collision iterations, collision.static_test_in_iterations off; twelfth session)
    _in_contact("scene (static test in the fail-safe)", "fig1_full", "collision.static_test_in_iterations=false"),
    _in_contact("scene (static test in the fail-safe)", "fig3_full", "collision.static_test_in_iterations=false"),
    # the diffusion in every 4th substep for 4 substeps (porous.diffusion_interval; twelfth session)
    _in_contact("scene (diffusion every 4 substeps)", "fig1_full", "porous.diffusion_interval=4"),
    _in_contact("scene (diffusion every 4 substeps)", "fig3_full", "porous.diffusion_interval=4"),
    # the edge contact tests capped at 128 registers per thread (timed: no change; off)
    _in_contact("scene (edge tests at 128 registers)", "fig1_full", "collision.edge_max_registers=128"),
    # all three defaults of the sixth session back at their fifth-session values
    _in_contact("scene (fifth-session switches)", "fig1_full", *FIFTH_SESSION),
    _in_contact("scene (fifth-session switches)", "fig3_full", *FIFTH_SESSION),
    # the divergence-free solve also held to a per-particle bound of 10 x its tolerance (the rule
    # until the fourteenth session; now the average alone, as in Bender & Koschier 2017)
    _in_contact("scene (divergence particle bound)", "fig1_full", "liquid.divergence_particle_bound=10"),
    _in_contact("scene (divergence particle bound)", "fig3_full", "liquid.divergence_particle_bound=10"),
    ("dam break", [0.5, 1.0, 2.0, 4.0], True, 2, 6, (), 0),
    ("dam break (reorder off)", [1.0, 4.0], True, 2, 3, ("liquid.reorder_interval=0",), 0),
)
"""`wick bench --suite`: every measurement of docs/performance.md from one command (the
seed's Table 2 scenes timed in contact, graphs against eager launches, the dam-break
scaling with and without particle reordering, and the graph-vs-eager determinism check)."""
SUITE_BUILDS = (
    # (tag, environment, scene, warmup, frames): the build settings of solver/build_options.py
    # are read when the solver is imported, so each row runs in a fresh process (tenth session)
    ("scene (fast math off)", {"WICK_FAST_MATH": "none"}, "fig1_full", CONTACT_WARMUP["fig1_full"], 12),
    ("scene (fast math off)", {"WICK_FAST_MATH": "none"}, "fig3_full", CONTACT_WARMUP["fig3_full"], 12),
    ("scene (grid-stride launches)", {"WICK_LEAN_LAUNCH": "0"}, "fig1_full", CONTACT_WARMUP["fig1_full"], 12),
)
"""`wick bench --suite` rows timed with another build setting, each against the suite's first runs."""
SUITE_DETERMINISM = ("demo", 8, ("shot.deterministic=true",))
"""(scene, frames, overrides) of the suite's graph-vs-eager determinism run."""


def markdown_table(results: list) -> str:
    """The benchmark table of docs/performance.md from bench results."""
    rows = ["| run | scene | liquid particles | cloth nodes | substeps | ms/frame median (p10–p90) | ms/substep "
            "| DFSPH iters div/dens | avg density error, every timed substep: mean / max | bytes/particle "
            "| µs/particle/frame | pair throughput vs peer |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    stages = []
    for r in results:
        if "determinism" in r:
            continue
        name = Path(r["scene"]).stem
        tag = r.get("tag", "")
        if "failed" in r:
            rows.append(f"| {tag} | {name} | – | – | – | **failed** at frame index {r['frame_index']}: {r['failed']} "
                        "| – | – | – | – | – | – |")
            continue
        ts = r.get("timed_frames_solves") or {}
        ratio = r.get("pair_throughput_ratio_vs_peer")
        rows.append(
            f"| {tag} | {name} | {r['particles']:,} | {r['cloth_nodes']:,} | {r['substeps']} "
            f"| {r['ms_per_frame_median']:.1f} ({r['ms_per_frame_p10']:.1f}–{r['ms_per_frame_p90']:.1f}) "
            f"| {r['ms_per_substep_median']:.2f} | {ts.get('divergence_iterations_mean', float('nan')):.1f} / "
            f"{ts.get('density_iterations_mean', float('nan')):.1f} | {100 * ts.get('density_error_mean', float('nan')):.3f} % / "
            f"{100 * ts.get('density_error_max', float('nan')):.3f} % | {r['bytes_per_particle']:.0f} "
            f"| {r['us_per_particle_per_frame']:.2f} | {f'{ratio:.2f}x' if ratio else '–'} |")
        if tag == "scene":
            st = sorted(r["stage_ms_per_frame"].items(), key=lambda kv: -kv[1])
            stages.append(f"* {name} (ms per frame, per-stage graph replay): "
                          + ", ".join(f"{k} {v:.1f}" for k, v in st if v >= 0.05))
            if r.get("kernels_ms_per_frame"):
                stages.append(f"  * top kernels (eager, ms per frame / launches): " + ", ".join(
                    f"{k['kernel']} {k['ms']:.1f} / {k['launches']:.0f}" for k in r["kernels_ms_per_frame"][:12]))
    det = [r["determinism"] for r in results if "determinism" in r]
    out = "\n".join(rows) + "\n"
    if stages:
        out += "\n" + "\n".join(stages) + "\n"
    for d in det:
        same = all(v == 0.0 for v in d["max_abs_dx_liquid_m"] + d["max_abs_dx_cloth_m"]) and all(d["particle_count_equal"])
        out += (f"\n* determinism ({'graphs vs eager' if d.get('second_run_eager') else 'run to run'}, "
                f"deterministic atomics {'on' if d.get('deterministic') else 'off'}), {Path(d['scene']).stem}, "
                f"{d['frames']} frames: {'bitwise identical' if same else 'max |dx| liquid per frame ' + ' '.join(f'{v:.1e}' for v in d['max_abs_dx_liquid_m'])}\n")
    return out


def precompile_cuda(cache_dir: Path, scenes, arch: int = 90, modules=None, overrides=()) -> dict:
    """Compile every Warp module the scenes use for CUDA `arch` (sm_90 = H100 / H200) into
    the kernel cache at cache_dir, here, without a GPU (Warp's NVRTC), and drop the CPU
    builds from it. Carried to a GPU machine and named by `WARP_CACHE_PATH`, it spares the
    first run there its kernel compilation (about 2 minutes of device time at fig1_full).

    Runs in a fresh interpreter: the kernel cache must be chosen before `wp.init()`.
    modules: only these module names (tests). overrides: `--set KEY=VALUE` for every scene
    (`shot.deterministic=true` builds the deterministic-mode kernels, which are other
    modules; run it a second time into the same DIR to have both). Returns {"modules": [...],
    "bytes": n}."""
    cache_dir = Path(cache_dir).resolve()
    cmd = [sys.executable, "-m", "wick.pipeline.bench", "--precompile-cuda", str(cache_dir), "--arch", str(int(arch))]
    for m in modules or ():
        cmd += ["--module", m]
    for o in overrides or ():
        cmd += ["--set", o]
    cmd += [str(_scene_path(s)) for s in scenes]
    env = dict(os.environ, WARP_CACHE_PATH=str(cache_dir))
    r = subprocess.run(cmd, env=env, capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"precompiling for sm_{arch} failed:\n{r.stderr[-3000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def cubin_registers(path) -> list:
    """Registers and stack frame per kernel of one CUDA cubin (an ELF file): the
    EIATTR_REGCOUNT and EIATTR_FRAME_SIZE attributes of its `.nv.info` section. Returns
    [{"kernel", "registers", "frame_bytes"}], largest register count first. A kernel's
    registers cap how many warps an SM holds (65,536 registers per SM: 255 per thread leaves
    8 warps, 128 leaves 16), which is what hides the memory latency of grid and BVH walks;
    frame bytes are local memory (spills and stacks). Read without a GPU from what
    `--precompile-cuda` built."""
    import struct

    b = Path(path).read_bytes()
    if b[:4] != b"\x7fELF" or b[4] != 2:
        raise ValueError(f"{path}: not a 64-bit ELF cubin")
    shoff = struct.unpack_from("<Q", b, 0x28)[0]
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", b, 0x3A)
    secs = [struct.unpack_from("<IIQQQQ", b, shoff + i * shentsize) for i in range(shnum)]
    stro = secs[shstrndx][4]

    def cstr(base, n):
        return b[base + n:b.index(b"\0", base + n)].decode()

    named = {cstr(stro, sh[0]): sh for sh in secs}
    regs, frame = {}, {}
    info = named.get(".nv.info")
    if info is not None:
        p, end = info[4], info[4] + info[5]
        while p < end:
            fmt, attr = b[p], b[p + 1]
            if fmt == 0x04:  # EIFMT_SVAL: u16 size, then (symbol, value) for these two attributes
                n = struct.unpack_from("<H", b, p + 2)[0]
                if attr in (0x2F, 0x12) and n >= 8:  # EIATTR_REGCOUNT, EIATTR_FRAME_SIZE
                    sym, val = struct.unpack_from("<II", b, p + 4)
                    (regs if attr == 0x2F else frame)[sym] = val
                p += 4 + n
            else:
                p += 4 if fmt in (0x02, 0x03) else 2
    symtab, strtab = named[".symtab"], named[".strtab"]
    out = []
    for sym, r in regs.items():
        name = cstr(strtab[4], struct.unpack_from("<I", b, symtab[4] + 24 * sym)[0])
        for suffix in ("_cuda_kernel_forward", "_cuda_kernel_backward"):
            if name.endswith(suffix):
                base = name[:-len(suffix)].rsplit("_", 1)[0]  # drop Warp's hash
                out.append({"kernel": base + ("" if suffix.endswith("forward") else " (adjoint)"), "registers": r,
                            "frame_bytes": frame.get(sym, 0)})
    return sorted(out, key=lambda k: (-k["registers"], k["kernel"]))


def cache_registers(cache_dir) -> list:
    """cubin_registers over every sm cubin of a Warp kernel cache, with the module name."""
    rows = []
    for f in sorted(Path(cache_dir).rglob("*.cubin")):
        mod = f.parent.name[3:].rsplit("_", 1)[0] if f.parent.name.startswith("wp_") else f.parent.name
        rows += [dict(r, module=mod) for r in cubin_registers(f)]
    return sorted(rows, key=lambda k: (-k["registers"], k["module"], k["kernel"]))


def _precompile_main(argv) -> int:
    """`python -m wick.pipeline.bench --precompile-cuda DIR --arch A [--module M ...] SCENE...`
    (WARP_CACHE_PATH = DIR, set by precompile_cuda)."""
    import argparse
    import shutil

    ap = argparse.ArgumentParser()
    ap.add_argument("--precompile-cuda", required=True)
    ap.add_argument("--arch", type=int, default=90)
    ap.add_argument("--module", action="append", default=[])
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("scenes", nargs="*")
    a = ap.parse_args(argv)
    import warp as wp

    wp.config.quiet = True
    wp.init()
    from .config import load_config
    from .runner import apply_determinism
    from .scene_builder import build_scene

    cfgs = [load_config(Path(sc), list(a.overrides)) for sc in a.scenes]
    modes = {bool(c.shot.deterministic) for c in cfgs}
    if len(modes) > 1:
        raise SystemExit("wick bench --precompile-cuda: the scenes mix shot.deterministic on and off; "
                         "precompile each mode in a run of its own")
    if cfgs:  # the mode is taken when a kernel module is created: before the solver is imported
        apply_determinism(cfgs[0])
    from wick.solver.simulation import Simulation

    for cfg in cfgs:  # building a scene defines (and on the CPU loads) every module it uses
        Simulation(build_scene(cfg), "cpu")
    import wick.solver.cloth.intersections  # noqa: F401  (the bench's self-intersection count)
    try:
        peer_module()  # the benchmark's peer, with its fast-math setting
    except Exception:
        pass
    from warp._src import context as ctx

    done = []
    for name, m in list(ctx.user_modules.items()):
        if a.module and m.name not in a.module:
            continue
        try:
            wp.compile_aot_module(m, arch=a.arch)
            done.append(m.name)
        except RuntimeError as e:  # modules of functions only ("no compilable kernels")
            if "No compilable kernels" not in str(e):
                raise
            continue
        # kernels launched with other block sizes (the cooperative walks, the edge contact tests)
        # need builds of their own: the module's LAUNCH_BLOCK_DIMS
        for bd in getattr(sys.modules.get(m.name), "LAUNCH_BLOCK_DIMS", ()):
            try:
                m._compile(None, output_arch=a.arch, options=m.resolve_options(wp.config, block_dim=int(bd)))
            except Exception as e:  # private Warp API: without it the GPU compiles this variant itself
                print(f"wick bench: {m.name} not precompiled for block_dim {bd} ({e})", file=sys.stderr)
    root = Path(wp.config.kernel_cache_dir)
    record_build(Path(a.precompile_cuda), a.arch, bool(cfgs and cfgs[0].shot.deterministic))
    for d in list(root.iterdir()):  # keep the CUDA builds only (the CPU ones are made where they run)
        if d.is_dir() and not any(f.suffix in (".cubin", ".ptx") for f in d.iterdir()):
            shutil.rmtree(d)
    size = sum(f.stat().st_size for f in root.rglob("*") if f.is_file())
    print(json.dumps({"modules": sorted(done), "bytes": size, "arch": a.arch, "cache": str(root)}))
    return 0


def _cmd_bench(args) -> int:
    import subprocess
    import sys
    import tempfile

    if args.precompile_cuda:
        scenes = args.scenes or ["fig1_full", "fig3_full", "demo"]
        res = precompile_cuda(Path(args.precompile_cuda), scenes, args.arch, overrides=args.overrides)
        print(f"wick bench: {len(res['modules'])} modules compiled for sm_{res['arch']} into {res['cache']} "
              f"({res['bytes'] / 2**20:.1f} MiB); on the GPU machine: export WARP_CACHE_PATH={Path(args.precompile_cuda).resolve()}")
        regs = cache_registers(res["cache"])
        top, seen = [], set()
        for r in regs:  # a module built for several block sizes lists its kernels once per build
            if (r["module"], r["kernel"]) not in seen:
                seen.add((r["module"], r["kernel"]))
                top.append(r)
        print("registers per thread (and stack frame bytes) of the heaviest kernels, from the sm cubins: " + ", ".join(
            f"{r['kernel']} {r['registers']}" + (f" ({r['frame_bytes']} B)" if r["frame_bytes"] else "")
            for r in top[:16]))
        if args.json:
            Path(args.json).write_text(json.dumps(dict(res, registers=regs), indent=1))
        return 0
    import warp as wp

    wp.init()
    device = args.device or ("cuda:0" if wp.is_cuda_available() else "cpu")
    results = []

    def run(path, graphs, note="", frames=None, warmup=None, overrides=None, kernels=None, tag=""):
        """One scene; a blow-up is reported (stage, reason, frame) and the next scene runs."""
        from wick.solver.health import SimulationBlowUp

        frames = args.frames if frames is None else frames
        warmup = args.warmup if warmup is None else warmup
        overrides = list(args.overrides) + list(overrides or ())
        kernels = args.kernels if kernels is None else kernels
        try:
            res = bench_scene(path, frames, warmup, device, overrides, graphs, kernels)
        except SimulationBlowUp as e:
            res = {"scene": str(path), "failed": str(e), "stage": e.stage, "frame_index": e.frame_index,
                   "cuda_graphs": bool(graphs), "tag": tag}
            print(f"\n== {path}: FAILED ({'CUDA graphs' if graphs else 'eager'}): {e}")
            results.append(res)
            save()
            return
        res["tag"] = tag
        res["overrides"] = overrides
        if note:
            print(note)
        _print(res)
        results.append(res)
        save()

    def save():
        """Results so far, written after every run: a machine lost mid-suite keeps what was measured."""
        if args.json:
            Path(args.json).write_text(json.dumps(results, indent=2))
        if args.markdown:
            Path(args.markdown).write_text(markdown_table(results))

    if args.suite:
        with tempfile.TemporaryDirectory() as td:
            only = [t.strip() for t in (args.suite_only or "").split(",") if t.strip()]
            for tag, items, graphs, warmup, frames, overrides, kernels in SUITE:
                if only and tag not in only:
                    continue
                for it in items:
                    path = scaling_config(it, Path(td)) if isinstance(it, float) else _scene_path(it)
                    run(path, graphs, f"  ({tag})", frames, warmup, overrides, kernels, tag)
            def fresh_process(bench_args, overrides, out: Path, env=None) -> list:
                """`wick bench BENCH_ARGS --json OUT` in a new interpreter (a kernel build
                setting or mode is taken at import): its results, [] if it wrote none."""
                out.unlink(missing_ok=True)
                cmd = [sys.executable, "-m", "wick.pipeline.cli", "bench", *bench_args, "--json", str(out)]
                for o in overrides:
                    cmd += ["--set", o]
                if args.device:
                    cmd += ["--device", args.device]
                subprocess.run(cmd, check=False, env=dict(os.environ, **(env or {})))
                return json.loads(out.read_text()) if out.exists() else []

            # other build settings (fast math, lean launches): a fresh process each
            for tag, env, scene, warmup, frames in SUITE_BUILDS:
                if only and tag not in only:
                    continue
                print(f"\n  ({tag}: {' '.join(f'{k}={v}' for k, v in env.items())}, a fresh process)", flush=True)
                for r in fresh_process([scene, "--warmup", str(warmup), "--frames", str(frames)], args.overrides,
                                       Path(td) / "build.json", env):
                    r["tag"] = tag
                    r["environment"] = env
                    results.append(r)
                save()
            # deterministic atomics change the generated code: a fresh process
            if only and "determinism" not in only:
                save()
                return 0
            scene, dframes, dover = SUITE_DETERMINISM
            results += fresh_process([scene, "--determinism", str(dframes), "--graph-vs-eager"],
                                     list(args.overrides) + list(dover), Path(td) / "det.json")
    else:
        for name in ([] if args.determinism else args.scenes):
            reps = max(1, int(args.repeat))
            for k in range(reps):
                run(_scene_path(name), not args.eager, tag=f"repeat {k + 1} of {reps}" if reps > 1 else "")
            if reps > 1:
                meds = [r["ms_per_frame_median"] for r in results[-reps:] if "ms_per_frame_median" in r]
                if meds:
                    print(f"\n== {name}: {len(meds)} runs, ms/frame medians " + " ".join(f"{m:.1f}" for m in meds)
                          + f"; median of the runs {float(np.median(meds)):.1f}, spread {min(meds):.1f}-{max(meds):.1f}")
            if args.compare_eager and not args.eager:
                run(_scene_path(name), False, "  (same scene, eager launches, no CUDA graphs)")
        if args.scaling:
            with tempfile.TemporaryDirectory() as td:
                for m in [float(s) for s in args.scaling.split(",")]:
                    run(scaling_config(m, Path(td)), not args.eager)
        if args.determinism:
            for name in args.scenes or ["demo"]:
                det = determinism_check(_scene_path(name), args.determinism, device, args.overrides,
                                        args.graph_vs_eager)
                what = "graphs vs eager" if args.graph_vs_eager else "run to run"
                print(f"\n== determinism ({what}) {det['scene']} on {device} (overrides {args.overrides}): "
                      "max |dx| liquid per frame " + " ".join(f"{v:.2e}" for v in det["max_abs_dx_liquid_m"])
                      + "; cloth " + " ".join(f"{v:.2e}" for v in det["max_abs_dx_cloth_m"])
                      + f"; equal counts {all(det['particle_count_equal'])}")
                results.append({"determinism": det})
    save()
    if args.markdown:
        print(f"\nmarkdown table: {args.markdown}")
    return 0


def register(subparsers):
    p = subparsers.add_parser("bench", help="GPU benchmark of scenes, with Warp's SPH example as a peer")
    p.add_argument("scenes", nargs="*", default=[], help="shot configs or names in configs/shots/")
    p.add_argument("--frames", type=int, default=10, help="timed frames per scene")
    p.add_argument("--warmup", type=int, default=3, help="frames before timing")
    p.add_argument("--device", default=None, help="warp device (default cuda:0 if present)")
    p.add_argument("--scaling", default="", help="liquid-only sizes in millions of particles, e.g. 0.5,1,2,4")
    p.add_argument("--json", default=None, help="write all results as JSON")
    p.add_argument("--repeat", type=int, default=1, metavar="N",
                   help="time each scene N times, each a fresh simulation (GPU runs of a folding cloth differ "
                        "run to run: the median of the runs and their spread)")
    p.add_argument("--eager", action="store_true", help="no CUDA graphs")
    p.add_argument("--compare-eager", action="store_true", help="also time each scene without CUDA graphs")
    p.add_argument("--determinism", type=int, default=0, metavar="FRAMES",
                   help="instead of timing: run each scene twice for FRAMES frames and report run-to-run differences")
    p.add_argument("--kernels", type=int, default=0, metavar="FRAMES",
                   help="after the timing: per-kernel times over FRAMES eager frames (the 30 largest printed, all in the JSON)")
    p.add_argument("--graph-vs-eager", action="store_true",
                   help="with --determinism: the second run launches eagerly (no CUDA graphs)")
    p.add_argument("--suite", action="store_true",
                   help="every measurement of docs/performance.md in one run (ignores SCENES, --frames, --warmup)")
    p.add_argument("--suite-only", default="", metavar="TAGS",
                   help="with --suite: only these comma-separated parts (run tags, e.g. 'scene,dam break', "
                        "or 'determinism'), to split the suite over several sessions of a lent machine")
    p.add_argument("--precompile-cuda", default=None, metavar="DIR",
                   help="instead of timing: compile the scenes' kernels for CUDA (--arch) into the Warp kernel "
                        "cache DIR, without a GPU; use it there with WARP_CACHE_PATH=DIR")
    p.add_argument("--arch", type=int, default=90, help="with --precompile-cuda: the CUDA arch (90: H100, H200)")
    p.add_argument("--markdown", default=None, help="also write the results as the docs' markdown table")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.set_defaults(func=_cmd_bench)


if __name__ == "__main__":
    raise SystemExit(_precompile_main(sys.argv[1:]))
