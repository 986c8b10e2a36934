"""`wick bench` on the CPU (issue 7): the benchmark's bookkeeping, not its speed. Every
timed substep's solver statistics are accumulated on the device, the stages and sub-stages
of the substep are all timed, the output stage is timed apart, and a scene that blows up
is reported without stopping the next one."""

from __future__ import annotations

import json

import pytest

from wick.pipeline.cli import main


@pytest.fixture(scope="module")
def bench_json(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench") / "b.json"
    # the demo's ball appears at t = 0.25 s: 7 warm-up frames at 24 fps bring it in
    rc = main(["bench", "demo", "--frames", "1", "--warmup", "7", "--device", "cpu", "--kernels", "1",
               "--set", "shot.substeps=4", "--json", str(out)])
    assert rc == 0
    return json.loads(out.read_text())[0]


def test_every_timed_substep_is_counted(bench_json):
    r = bench_json
    assert r["substeps"] == 4 and r["frames_timed"] == 1
    ts = r["timed_frames_solves"]
    assert ts["substeps"] == 4  # one device record per timed substep, none from warm-up or profiling
    assert r["particles"] > 100  # the ball is in
    # the per-particle figures use the particles of the timed frames, not those left at the end
    assert len(r["particles_timed"]) == 1 and r["particles"] == r["particles_timed"][0]
    assert r["particles_end"] > 0
    assert abs(r["us_per_particle_per_frame"] - 1000.0 * r["ms_per_frame_median"] / r["particles"]) < 1e-9
    assert 1.0 <= ts["divergence_iterations_mean"] and 2.0 <= ts["density_iterations_mean"]  # the solves' minimums
    assert 0.0 <= ts["density_error_mean"] <= ts["density_error_max"] <= 0.001  # within the 0.1 % tolerance
    assert r["timed_frames_cloth"]["collision_substeps"] == 4
    assert r["timed_frames_cloth"]["pd_iterations"] == 20
    # one self-intersection count per timed frame: the demo's hammock never crosses itself
    assert r["cloth_self_intersections"] == [0]
    assert set(r["fast_math"]) <= {"sph", "coupling", "cloth", "ccd"} and isinstance(r["lean_launch"], bool)


def test_stages_and_sub_stages_are_all_timed(bench_json):
    st = bench_json["stage_ms_per_frame"]
    want = {"control", "coupling_pores", "sph_neighbor_search", "sph_divergence_solve", "sph_density_solve",
            "liquid_cloth_ccd", "coupling_pore_grid", "coupling_attach", "coupling_forces", "cloth_pd",
            "cloth_strain_limit", "cloth_collision_iterations", "cloth_failsafe", "cloth_collisions", "porous_share_motion", "porous_ccd_pass2", "porous_grids",
            "porous_flow", "porous_absorb", "porous_emit", "porous_diffusion", "compact"}
    assert want <= set(st), want - set(st)
    assert all(v >= 0.0 for v in st.values())
    ks = {k["kernel"] for k in bench_json["kernels_ms_per_frame"]}
    assert "apply_pressure_laned" in ks  # (liquid.solver_lanes auto: on the CPU the laned kernel, one lane)
    # coupling.cooperative_walks auto on the CPU (this bench's --device): one thread per query,
    # the same sums as the cooperative walks a GPU runs, faster there
    coop = {"diffusion_exchange_coop", "pore_absorb_coop", "absorb_liquid_coop"}
    plain = {"diffusion_exchange", "pore_absorb", "absorb_liquid"}
    assert plain <= ks and not coop & ks, ks & (coop | plain)
    o = bench_json["output"]
    assert o["frame_state_ms"] > 0.0 and o["usd_frame_ms"] > 0.0


def test_a_scene_that_blows_up_is_reported_and_the_next_runs(tmp_path, monkeypatch, capsys):
    import wick.pipeline.bench as bench
    from wick.solver.health import SimulationBlowUp

    real = bench.bench_scene
    calls = []

    def fake(path, *a, **k):
        calls.append(path.name)
        if path.name == "demo.yaml":
            raise SimulationBlowUp("cloth", "cloth edge stretched 5 x its stretch limit (bound 3)", 7)
        return real(path, *a, **k)

    monkeypatch.setattr(bench, "bench_scene", fake)
    out = tmp_path / "b.json"
    rc = main(["bench", "demo", "fig2_small", "--frames", "1", "--warmup", "0", "--device", "cpu",
               "--set", "shot.substeps=2", "--json", str(out)])
    assert rc == 0 and calls == ["demo.yaml", "fig2_small.yaml"]
    res = json.loads(out.read_text())
    assert res[0]["stage"] == "cloth" and res[0]["frame_index"] == 7 and "stretched" in res[0]["failed"]
    assert res[1]["substeps"] == 2 and "FAILED" in capsys.readouterr().out


def test_suite_runs_every_measurement_and_writes_the_table(tmp_path, monkeypatch):
    """`wick bench --suite` (here with a CPU-sized suite): every run of the suite lands in the
    JSON and as a row of the markdown table, the dam breaks carry their override, and the
    graph-vs-eager determinism run (a fresh process) reports bitwise identical runs on the CPU."""
    import wick.pipeline.bench as bench

    monkeypatch.setattr(bench, "SUITE", (
        ("scene", ["demo"], True, 0, 1, ("shot.substeps=2",), 0),
        ("dam break (reorder off)", [0.0005], True, 0, 1, ("liquid.reorder_interval=0",), 0),
    ))
    monkeypatch.setattr(bench, "SUITE_DETERMINISM", ("demo", 2, ("shot.substeps=2",)))
    monkeypatch.setattr(bench, "SUITE_BUILDS", (("scene (fast math off)", {"WICK_FAST_MATH": "none"}, "demo", 0, 1),))
    out, md = tmp_path / "s.json", tmp_path / "s.md"
    rc = main(["bench", "--suite", "--device", "cpu", "--json", str(out), "--markdown", str(md)])
    assert rc == 0
    res = json.loads(out.read_text())
    runs = [r for r in res if "determinism" not in r]
    assert [r["tag"] for r in runs] == ["scene", "dam break (reorder off)", "scene (fast math off)"]
    # the build-setting row ran in a fresh process with its environment (fast math off there,
    # the default, every group, in this one)
    assert runs[2]["fast_math"] == [] and runs[2]["environment"] == {"WICK_FAST_MATH": "none"}
    assert set(runs[0]["fast_math"]) == {"sph", "coupling", "cloth", "ccd"}
    assert runs[1]["overrides"] == ["liquid.reorder_interval=0"] and runs[1]["cloth_nodes"] == 0
    assert runs[1]["particles"] > 300  # ~0.0005 M: a 8^3 block
    det = [r["determinism"] for r in res if "determinism" in r]
    assert len(det) == 1 and det[0]["second_run_eager"] and det[0]["frames"] == 2
    assert all(v == 0.0 for v in det[0]["max_abs_dx_cloth_m"])  # the CPU runs are identical
    text = md.read_text()
    assert text.count("\n| scene | demo |") == 1 and "| dam break (reorder off) | scale_0.0005M |" in text
    assert "bitwise identical" in text


def test_the_peer_sees_our_mean_neighbour_count_on_sparse_positions():
    """Warp's SPH example is timed on our positions with its smoothing length bisected to our
    mean neighbour count, also for a clumped set (a dense cloud plus a far, sparse spray)
    where a bounding-box estimate is off by a large factor; its pair count is its own
    measured neighbour count."""
    import numpy as np

    from wick.pipeline.bench import peer_pair_throughput

    rng = np.random.default_rng(3)
    cloud = rng.uniform(0.0, 0.12, size=(2000, 3))
    spray = rng.uniform(-1.0, 1.0, size=(200, 3))
    x = np.concatenate([cloud, spray]).astype(np.float32)
    lo, hi = x.min(axis=0), x.max(axis=0)
    h_box = (3.0 * 30.0 * np.prod(hi - lo) / (4.0 * np.pi * len(x))) ** (1.0 / 3.0)
    peer = peer_pair_throughput(x, 30.0, "cpu", repeats=1)
    assert abs(peer["mean_neighbors"] - 30.0) / 30.0 < 0.02
    assert peer["smoothing_length_m"] < 0.5 * h_box  # the bounding-box guess was far off
    assert peer["pairs"] == pytest.approx(peer["mean_neighbors"] * len(x))
    assert peer["pairs_per_s"] > 0.0
    # the peer is compiled with our SPH kernels' CUDA fast-math setting (like with like)
    from wick.solver.build_options import fast_math_groups

    assert peer["peer_fast_math"] == ("sph" in fast_math_groups())


def test_suite_part_and_results_written_after_every_run(tmp_path, monkeypatch):
    """`--suite-only` runs just the named parts, and the JSON holds every finished run even when
    a later run dies (a lent machine taken back mid-suite keeps what was measured)."""
    import wick.pipeline.bench as bench

    monkeypatch.setattr(bench, "SUITE", (
        ("scene", ["demo"], True, 0, 1, ("shot.substeps=2",), 0),
        ("dam break", [0.0005, 0.001], True, 0, 1, (), 0),
        ("dam break (reorder off)", [0.0005], True, 0, 1, ("liquid.reorder_interval=0",), 0),
    ))
    real = bench.bench_scene
    calls = []

    def fake(path, *a, **k):
        calls.append(path.name)
        if len(calls) == 2:
            raise RuntimeError("machine taken back")
        return real(path, *a, **k)

    monkeypatch.setattr(bench, "bench_scene", fake)
    out = tmp_path / "s.json"
    rc = main(["bench", "--suite", "--suite-only", "dam break", "--device", "cpu", "--json", str(out)])
    assert rc != 0
    assert calls == ["scale_0.0005M.yaml", "scale_0.001M.yaml"]  # no fig scene, no reorder-off part
    res = json.loads(out.read_text())
    assert len(res) == 1 and res[0]["tag"] == "dam break" and res[0]["particles"] > 300


def test_precompile_cuda_writes_sm90_binaries_named_as_the_gpu_will_look_them_up(tmp_path):
    """`wick bench --precompile-cuda DIR`: Warp's NVRTC builds the modules for sm_90 here,
    without a GPU, into a kernel cache a GPU machine can use (WARP_CACHE_PATH). The binary
    of a module sits under the identifier (name + content hash) the loader computes, and the
    CPU builds made on the way are dropped."""
    import warp as wp

    from wick.pipeline.bench import precompile_cuda
    from wick.solver import neighbors

    res = precompile_cuda(tmp_path / "cache", ["demo"], arch=90, modules=["wick.solver.neighbors"])
    assert res["modules"] == ["wick.solver.neighbors"] and res["bytes"] > 0
    root = tmp_path / "cache" / wp.config.version
    ident = wp.get_module(neighbors.__name__).get_module_identifier()
    assert (root / ident / f"{ident}.sm90.cubin").is_file()
    assert all(any(f.suffix in (".cubin", ".ptx") for f in d.iterdir()) for d in root.iterdir() if d.is_dir())
    # and the variant for the block size its cooperative kernel is launched with (LAUNCH_BLOCK_DIMS)
    assert neighbors.LAUNCH_BLOCK_DIMS == (neighbors.COOP_LANES,)
    ident32 = wp.get_module(neighbors.__name__).get_module_identifier(block_dim=neighbors.COOP_LANES)
    assert ident32 != ident and (root / ident32 / f"{ident32}.sm90.cubin").is_file()
    # the registers and frames of its kernels, read from the cubin (what decides occupancy)
    from wick.pipeline.bench import cubin_registers

    regs = {r["kernel"]: r for r in cubin_registers(root / ident / f"{ident}.sm90.cubin")}
    assert set(wp.get_module(neighbors.__name__).kernels) == set(regs)  # every kernel, by name
    assert all(16 <= r["registers"] <= 255 and r["frame_bytes"] >= 0 for r in regs.values())
    assert not any(k.endswith("(adjoint)") for k in regs)  # forward-only modules (enable_backward off)
    with pytest.raises(ValueError, match="not a 64-bit ELF"):
        cubin_registers(root / ident / f"{ident}.meta")
    # the cache says what it was built for: this commit and build setting, so a GPU run with
    # this setting is quiet and one with another (fast math off) is warned it will compile
    from wick.pipeline.bench import BUILDS_FILE, missing_build_warning

    builds = json.loads((tmp_path / "cache" / BUILDS_FILE).read_text())
    assert len(builds) == 1 and builds[0]["arch"] == 90 and builds[0]["deterministic"] is False
    assert missing_build_warning(tmp_path / "cache", False) is None
    import os

    old = os.environ.get("WICK_FAST_MATH")
    os.environ["WICK_FAST_MATH"] = "none"
    try:
        w = missing_build_warning(tmp_path / "cache", False)
    finally:
        if old is None:
            del os.environ["WICK_FAST_MATH"]
        else:
            os.environ["WICK_FAST_MATH"] = old
    assert w is not None and "fast math off" in w and "compiled here" in w
    assert missing_build_warning(tmp_path / "cache", True) is not None  # deterministic kernels: not built
    assert missing_build_warning(tmp_path / "nothing", False) is None  # a cache that says nothing


def test_collision_module_builds_for_sm90_in_deterministic_mode(tmp_path):
    """The cloth collision module (with the register-capped edge kernel) builds for sm_90 with
    Warp's deterministic atomics, which `shot.deterministic` and the benchmark's determinism
    check turn on: with shared-memory spilling asked for the capped kernel, ptxas refused the
    module there ("Smem spilling should not be enabled when functions use abi", C7800) and the
    determinism check failed on an H100. A fresh process: the mode must be set before any
    module loads."""
    import subprocess
    import sys

    code = (
        "import warp as wp\n"
        f"wp.config.kernel_cache_dir = {str(tmp_path)!r}\n"  # a fresh cache: really built here
        "wp.config.quiet = True\n"
        "wp.config.deterministic = wp.config.DeterministicMode.RUN_TO_RUN\n"
        "wp.init()\n"
        "import wick.solver.cloth.collisions_bridson2002 as m\n"
        "mod = wp.get_module(m.__name__)\n"
        "mod._compile(None, output_arch=90, options=mod.resolve_options(wp.config, block_dim=128))\n"
        "print('built', sorted(k for k in mod.kernels if k.startswith('edge_contacts')))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "built ['edge_contacts', 'edge_contacts_capped', 'edge_contacts_listed', 'edge_contacts_listed_capped']" in r.stdout


def test_repeat_times_fresh_runs_and_prints_their_spread(tmp_path, capsys):
    out = tmp_path / "r.json"
    rc = main(["bench", "demo", "--frames", "1", "--warmup", "0", "--device", "cpu", "--repeat", "2",
               "--set", "shot.substeps=2", "--json", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())
    assert [r["tag"] for r in res] == ["repeat 1 of 2", "repeat 2 of 2"]
    # fresh simulations: on the CPU the two runs simulate the same particles
    assert res[0]["particles_timed"] == res[1]["particles_timed"]
    assert "median of the runs" in capsys.readouterr().out


def test_pipelined_timed_frames_measure_the_same_frames_as_frames_in_turn(tmp_path):
    """shot.pipelined_frames (the default, as `wick run` steps): each timed frame's checks are
    read while the next frame simulates. The timed frames are the same frames: the same
    particle counts, self-intersection counts (from each frame's own cloth, copied on the device
    before the next frame runs) and solver statistics as the timing with the frames in turn."""
    res = {}
    for tag, extra in (("piped", []), ("serial", ["--set", "shot.pipelined_frames=false"])):
        out = tmp_path / f"{tag}.json"
        rc = main(["bench", "demo", "--frames", "3", "--warmup", "7", "--device", "cpu",
                   "--set", "shot.substeps=4", "--json", str(out)] + extra)
        assert rc == 0
        res[tag] = json.loads(out.read_text())[0]
    a, b = res["piped"], res["serial"]
    assert a["pipelined_frames"] is True and b["pipelined_frames"] is False
    assert len(a["ms_per_frame"]) == 3 and all(v > 0.0 for v in a["ms_per_frame"])
    assert a["particles_timed"] == b["particles_timed"] and a["particles_timed"][0] > 100
    assert a["cloth_self_intersections"] == b["cloth_self_intersections"] and len(a["cloth_self_intersections"]) == 3
    assert a["timed_frames_solves"] == b["timed_frames_solves"]
    assert a["timed_frames_solves"]["substeps"] == 12
