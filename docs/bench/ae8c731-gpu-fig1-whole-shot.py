"""fig1_full's whole shot (frames 1-90) on a GPU, frame by frame, for comparing settings
(twenty-first session, docs/performance.md): 20 against 16 substeps, the serial order against
the concurrent cloth.

    python docs/bench/ae8c731-gpu-fig1-whole-shot.py TAG OUTDIR [key=value ...]

Environment: WICK_STATE=path.npz starts from a saved state (Simulation.state_dict, e.g. the one
after frame 9 of `5e3808f-cpu-fig1-impact-stages.py save 9`), WICK_FRAMES=N runs N frames only
(the CPU comparisons of the twenty-first session: frames 10-40 from the state after frame 9).

Writes OUTDIR/TAG.json: per frame the ledger (absorbed, free, in flight, killed, error), the
particles left, the hammock's sag (its lowest node and its centre node), the fastest cloth node
and liquid particle, the drips emitted so far, the cloth's self-intersections, the DFSPH
statistics of every substep of the frame (density error mean / max, iterations) and the frame's
wall time; and OUTDIR/TAG.npz: the cloth's positions at frames 10, 20, 30, 45, 60, 90.
"""
import json
import os
import sys
import time

import numpy as np
import warp as wp

wp.config.quiet = True
from wick.pipeline.config import load_config
from wick.pipeline.scene_builder import build_scene
from wick.solver.cloth.intersections import SelfIntersectionCounter
from wick.solver.profiler import SolveStatsAccumulator
from wick.solver.simulation import Simulation

CFG = "configs/shots/fig1_full.yaml"
tag, outdir = sys.argv[1], sys.argv[2]
sets = sys.argv[3:]
cfg = load_config(CFG, sets)
dev = "cuda:0" if wp.is_cuda_available() else "cpu"
frames = int(cfg.shot.frame_end - cfg.shot.frame_start + 1)
sim = Simulation(build_scene(cfg), dev)
sim.prime()
if os.environ.get("WICK_STATE"):
    sim.load_state_dict(dict(np.load(os.environ["WICK_STATE"])))
    frames -= sim.frame_index
if os.environ.get("WICK_FRAMES"):
    frames = int(os.environ["WICK_FRAMES"])
lq, cl, co = sim.liquid, sim.cloth, sim.coupler
acc = SolveStatsAccumulator(lq)
sim.substep_hooks.append(acc.record)
cross = SelfIntersectionCounter(cl.tri_indices, cl.edges, cl.node_count, dev)
res = int(round(np.sqrt(cl.node_count)))
centre = (res // 2) * res + res // 2
rows, keep = [], {}
t_all = time.perf_counter()
for f in range(frames):
    acc.acc.zero_()
    t0 = time.perf_counter()
    sim.step_frame()
    wp.synchronize_device(dev)
    ms = 1000.0 * (time.perf_counter() - t0)
    led = co.ledger()
    x = cl.x.numpy()
    v = np.linalg.norm(cl.v.numpy(), axis=1)
    n = lq.active_count()
    lv = np.linalg.norm(lq.v.numpy()[:n], axis=1) if n else np.zeros(1)
    em = co._stats.numpy().tolist()
    s = acc.read()
    row = dict(frame=sim.frame_index, ms=ms, particles=n, cloth_y_min=float(x[:, 1].min()),
               cloth_y_centre=float(x[centre, 1]), cloth_v_max=float(v.max()),
               cloth_v_p99=float(np.percentile(v, 99)), liquid_v_max=float(lv.max()),
               liquid_fast=int((lv > 5.0).sum()), emission_stats=em,
               self_intersections=int(cross.count(cl.x)), **{"ledger_" + k: float(w) for k, w in led.items()},
               **{"solve_" + k: w for k, w in s.items()})
    rows.append(row)
    if sim.frame_index in (10, 20, 30, 40, 45, 60, 90):
        keep[f"x{sim.frame_index}"] = x
    print(f"{tag} f{sim.frame_index:3d} {ms:7.1f} ms n {n:6d} abs {led['absorbed']:.4f} killed {led.get('killed', 0):.4f} "
          f"ymin {row['cloth_y_min']:.4f} yc {row['cloth_y_centre']:.4f} cv {row['cloth_v_max']:.2f} "
          f"lv {row['liquid_v_max']:.2f} si {row['self_intersections']} dens max {100 * s['density_error_max']:.3f} %",
          flush=True)
out = dict(tag=tag, sets=sets, device=str(wp.get_device(dev).name), substeps=cfg.shot.substeps,
           wall_s=time.perf_counter() - t_all, rows=rows)
json.dump(out, open(f"{outdir}/{tag}.json", "w"))
np.savez_compressed(f"{outdir}/{tag}.npz", **keep)
