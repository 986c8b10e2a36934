"""fig1_full's impact on the CPU with and without the compliant pores ((A6), twentieth session,
docs/performance.md): from the state after frame 9 (`5e3808f-cpu-fig1-impact-stages.py save 9`
-> /tmp/fig1_state9.npz), frames 10.. substep by substep.

    python docs/bench/80c9224-cpu-fig1-compliant-pores.py off|on FRAMES [key=value ...]

Prints, after every substep, the fastest cloth node, the liquid's fastest particle and how many
move faster than 5 m/s, the DFSPH iterations, and after every frame the ledger's absorbed mass,
the particles left and the hammock's sag (the lowest cloth node).
"""
import sys

import numpy as np
import warp as wp

wp.config.quiet = True
from wick.pipeline.config import load_config
from wick.pipeline.scene_builder import build_scene
from wick.solver.simulation import Simulation

CFG = "configs/shots/fig1_full.yaml"
STATE = "/tmp/fig1_state9.npz"
mode, frames = sys.argv[1], int(sys.argv[2])
sets = [f"coupling.compliant_pores={'true' if mode == 'on' else 'false'}"] + sys.argv[3:]
cfg = load_config(CFG, sets)
sim = Simulation(build_scene(cfg), "cpu")
sim.prime()
sim.load_state_dict(dict(np.load(STATE)))
lq, cl, co = sim.liquid, sim.cloth, sim.coupler
print("sets", sets, "compliant", co.compliant_pores, flush=True)
for f in range(frames):
    for k in range(cfg.shot.substeps):
        sim.substep()
        n = lq.active_count()
        s = np.linalg.norm(lq.v.numpy()[:n], axis=1)
        cs = np.linalg.norm(cl.v.numpy(), axis=1)
        st = lq.stats()
        print(f"f{sim.frame_index + 1} s{k:2d} cloth vmax {cs.max():6.2f} p99 {np.percentile(cs, 99):5.2f} | liquid vmax "
              f"{s.max():6.2f} n>5 {(s > 5).sum():5d} | it div {st['divergence_iterations']} dens {st['density_iterations']}"
              f" err {100 * st['density_error']:.3f} %", flush=True)
    co.flush_diffusion()
    sim.frame_index += 1
    sim.end_frame_checks()
    n = lq.active_count()
    print(f"== frame {sim.frame_index}: particles {n}, absorbed {co.ledger()['absorbed']:.4f} kg killed {co.ledger()['killed']:.4f}, "
          f"cloth y min {cl.x.numpy()[:, 1].min():.4f}", flush=True)
