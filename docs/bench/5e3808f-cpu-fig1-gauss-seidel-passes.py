# Gauss-Seidel passes of the whole substep: the liquid steps against pores moving at the cloth velocity
# the previous pass ended with (a strong-coupling experiment; CPU, fig1_full's frame 10 from the state that
# `python docs/bench/5e3808f-cpu-fig1-impact-stages.py save 9` writes). Usage: python THIS PASSES SUBSTEPS
import sys, numpy as np, warp as wp
wp.config.quiet = True
from wick.pipeline.config import load_config
from wick.pipeline.scene_builder import build_scene
from wick.solver.simulation import Simulation
from wick.solver.coupling.pore_particles import interpolate_pores
npass = int(sys.argv[1]); nsub = int(sys.argv[2])
cfg = load_config("/work/main/configs/shots/fig1_full.yaml", sys.argv[3:])
sim = Simulation(build_scene(cfg), "cpu"); sim.prime()
sim.load_state_dict(dict(np.load("/tmp/fig1_state9.npz")))
cl, lq, co = sim.cloth, sim.liquid, sim.coupler
orig = co.update_pore_particles
vp = {"v": None}
tmpx = wp.zeros_like(co.pore_x)
def patched():
    orig()
    if vp["v"] is not None:
        wp.launch(interpolate_pores, dim=co.pore_count, inputs=[cl.x, vp["v"], co.pore_nodes, co.pore_bary],
                  outputs=[tmpx, co.pore_v], device=sim.device)
co.update_pore_particles = patched
for k in range(nsub):
    st = {kk: (vv.copy() if hasattr(vv, "copy") else vv) for kk, vv in sim.state_dict().items()}
    vp["v"] = None
    sim.substep()
    diffs = []
    for it in range(npass - 1):
        v1 = wp.array(cl.v.numpy(), dtype=wp.vec3, device=sim.device)
        sim.load_state_dict(st)
        vp["v"] = v1
        sim.substep()
        diffs.append(float(np.abs(cl.v.numpy() - v1.numpy()).max()))
    n = lq.active_count(); lv = np.linalg.norm(lq.v.numpy()[:n], axis=1)
    print(f"sub {k}: cloth vmax {np.linalg.norm(cl.v.numpy(), axis=1).max():.2f} | liquid vmax {lv.max():.2f} n>5 {(lv > 5).sum()} | pass-to-pass max |dv| {[round(x, 2) for x in diffs]}", flush=True)
