# Aitken-relaxed Gauss-Seidel passes of the whole substep (OMEGA0=0.5 the first relaxation): the liquid steps against pores moving at the cloth velocity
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
omega0 = float(__import__("os").environ.get("OMEGA0", "0.5"))
for k in range(nsub):
    st = {kk: (vv.copy() if hasattr(vv, "copy") else vv) for kk, vv in sim.state_dict().items()}
    vp["v"] = None
    sim.substep()
    v_in = cl.v.numpy().copy()  # pass 1's result: the first guess of the cloth velocity the pores move at
    diffs = []; r_prev = None; om = omega0
    for it in range(npass - 1):
        sim.load_state_dict(st)
        vp["v"] = wp.array(v_in, dtype=wp.vec3, device=sim.device)
        sim.substep()
        out = cl.v.numpy().copy()
        r = (out - v_in).ravel().astype(np.float64)
        diffs.append(float(np.abs(r).max()))
        if r_prev is not None:  # Aitken's dynamic relaxation (Kuettler & Wall 2008)
            dr = r - r_prev
            om = -om * float(r_prev @ dr) / max(float(dr @ dr), 1e-30)
            om = min(max(om, 0.05), 1.0)
        v_in = v_in + om * r.reshape(v_in.shape).astype(np.float32)
        r_prev = r
    n = lq.active_count(); lv = np.linalg.norm(lq.v.numpy()[:n], axis=1)
    cv = np.linalg.norm(cl.v.numpy(), axis=1); j = int(cv.argmax()); cx = cl.x.numpy()
    inside = np.zeros(len(cv), bool); g = np.arange(len(cv)); inside[((g // 121) >= 39) & ((g // 121) <= 81) & ((g % 121) >= 39) & ((g % 121) <= 81)] = True
    print(f"   fastest node ({j // 121},{j % 121}) x {cx[j].round(3)} v {cl.v.numpy()[j].round(2)}; under the block max {cv[inside].max():.2f}, outside max {cv[~inside].max():.2f}")
    print(f"sub {k}: cloth vmax {np.linalg.norm(cl.v.numpy(), axis=1).max():.2f} | liquid vmax {lv.max():.2f} n>5 {(lv > 5).sum()} | pass-to-pass max |dv| {[round(x, 2) for x in diffs]} omega {om:.2f}", flush=True)
