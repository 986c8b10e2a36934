"""fig1_full frame 10 on the CPU, substeps 8-14, from /tmp/fig1_state9.npz: the fastest cloth node after each substep and
what moved it (twentieth session, docs/performance.md): the velocity change the pores' forces and the CCD's impulses give
its compound (dv = f dt / (m + m_a)).

    python docs/bench/80c9224-cpu-fig1-fastest-node.py on|off
"""
import sys, numpy as np, warp as wp
wp.config.quiet = True
from wick.pipeline.config import load_config
from wick.pipeline.scene_builder import build_scene
from wick.solver.simulation import Simulation
import wick.solver.coupling.coupler as C
mode = sys.argv[1]
cfg = load_config("configs/shots/fig1_full.yaml", [f"coupling.compliant_pores={'true' if mode=='on' else 'false'}"])
sim = Simulation(build_scene(cfg), "cpu"); sim.prime()
sim.load_state_dict(dict(np.load("/tmp/fig1_state9.npz")))
lq, cl, co = sim.liquid, sim.cloth, sim.coupler
snap = {}
orig_f = C.Coupler.liquid_to_cloth_forces
def f_patch(self):
    snap["ccd"] = cl.external_force.numpy().copy()
    orig_f(self)
    snap["tot"] = cl.external_force.numpy().copy()
    snap["ma"] = cl.node_added_mass.numpy().copy()
    snap["ratio"] = self.node_share_ratio.numpy().copy()
    snap["v0"] = cl.v.numpy().copy()
C.Coupler.liquid_to_cloth_forces = f_patch
dt = co.sub_dt
m = (cl.node_solid_mass.numpy() + cl.node_liquid_mass.numpy())
for k in range(15):
    sim.substep()
    if k < 8: continue
    v = cl.v.numpy(); s = np.linalg.norm(v, axis=1)
    j = int(np.argmax(s))
    mk = float(cl.node_solid_mass.numpy()[j] + cl.node_liquid_mass.numpy()[j])
    M = mk + snap["ma"][j]
    fc = snap["ccd"][j]; fp = snap["tot"][j] - fc
    print(f"s{k} node {j} |v| {s[j]:.2f} vy {v[j][1]:.2f} v0y {snap['v0'][j][1]:.2f} | m_k {mk:.2e} m_a {snap['ma'][j]:.2e} ratio {snap['ratio'][j]:.2f} | "
          f"dv_pores_y {fp[1]*dt/M:.2f} dv_ccd_y {fc[1]*dt/M:.2f} | x {cl.x.numpy()[j].round(3)}", flush=True)
