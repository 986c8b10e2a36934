"""Repeated passes of the whole substep at fig1_full's impact (a strong-coupling experiment, CPU,
nineteenth session, docs/performance.md): each substep is run again from its start, the liquid
stepping against pores that move at the cloth velocity of the previous pass.

    python docs/bench/5e3808f-cpu-fig1-impact-stages.py save 9            # the state after frame 9
    python docs/bench/5e3808f-cpu-fig1-substep-passes.py PASSES SUBSTEPS plain    # Gauss-Seidel
    python docs/bench/5e3808f-cpu-fig1-substep-passes.py PASSES SUBSTEPS aitken   # Aitken-relaxed

plain: the next pass's pore velocities are the last pass's cloth velocities. aitken: they are
relaxed, v += omega r, with Aitken's dynamic factor (Kuettler & Wall 2008), OMEGA0 (default 0.5)
the first one.
"""
import os
import pathlib
import sys

import numpy as np
import warp as wp

wp.config.quiet = True
from wick.pipeline.config import load_config
from wick.pipeline.scene_builder import build_scene
from wick.solver.coupling.pore_particles import interpolate_pores
from wick.solver.simulation import Simulation

CFG = pathlib.Path(__file__).resolve().parents[2] / "configs/shots/fig1_full.yaml"
STATE = "/tmp/fig1_state9.npz"  # (5e3808f-cpu-fig1-impact-stages.py save 9)
npass, nsub, mode = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
aitken = mode == "aitken"
cfg = load_config(str(CFG), [])
sim = Simulation(build_scene(cfg), "cpu")
sim.prime()
sim.load_state_dict(dict(np.load(STATE)))
cl, lq, co = sim.cloth, sim.liquid, sim.coupler
res = int(round(np.sqrt(cl.x.shape[0])))  # the square grid cloth
x0 = cl.x.numpy()
block = (np.abs(x0[:, 0]) <= 0.2101) & (np.abs(x0[:, 2]) <= 0.2101)  # under the 0.42 m block (its x, z span)

# the pores the liquid sees move at `pore_cloth_v` (None: the cloth's own velocity)
pore_cloth_v = None
pore_x_unused = wp.zeros_like(co.pore_x)
update_pores = co.update_pore_particles


def update_pores_at_given_velocity():
    update_pores()
    if pore_cloth_v is not None:
        wp.launch(interpolate_pores, dim=co.pore_count, inputs=[cl.x, pore_cloth_v, co.pore_nodes, co.pore_bary],
                  outputs=[pore_x_unused, co.pore_v], device=sim.device)


co.update_pore_particles = update_pores_at_given_velocity
omega0 = float(os.environ.get("OMEGA0", "0.5"))
for k in range(nsub):
    start = {key: np.array(val, copy=True) for key, val in sim.state_dict().items()}  # (CPU .numpy() are views)
    pore_cloth_v = None
    sim.substep()
    v_in = cl.v.numpy().copy()  # pass 1: the cloth velocity the next pass's pores move at
    changes, r_prev, omega = [], None, (omega0 if aitken else 1.0)
    for _ in range(npass - 1):
        sim.load_state_dict(start)
        pore_cloth_v = wp.array(v_in, dtype=wp.vec3, device=sim.device)
        sim.substep()
        r = (cl.v.numpy() - v_in).ravel().astype(np.float64)
        changes.append(float(np.abs(r).max()))
        if aitken and r_prev is not None:
            dr = r - r_prev
            omega = min(max(-omega * float(r_prev @ dr) / max(float(dr @ dr), 1e-30), 0.05), 1.0)
        v_in = v_in + omega * r.reshape(v_in.shape).astype(np.float32)
        r_prev = r
    cv = np.linalg.norm(cl.v.numpy(), axis=1)
    j = int(cv.argmax())
    n = lq.active_count()
    lv = np.linalg.norm(lq.v.numpy()[:n], axis=1)
    print(f"substep {k}: cloth vmax {cv.max():.2f} (node ({j // res},{j % res}); under the block {cv[block].max():.2f}, "
          f"outside {cv[~block].max():.2f}) | liquid vmax {lv.max():.2f}, > 5 m/s {(lv > 5).sum()} | "
          f"pass-to-pass largest change {[round(x, 2) for x in changes]} | omega {omega:.2f}", flush=True)
