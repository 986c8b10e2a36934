import sys, numpy as np, warp as wp
wp.config.quiet = True
from wick.pipeline.config import load_config
from wick.pipeline.scene_builder import build_scene
from wick.solver.simulation import Simulation
cfg = load_config(str(__import__("pathlib").Path(__file__).resolve().parents[2] / "configs/shots/fig1_full.yaml"), ["coupling.concurrent_cloth=true"] if sys.argv[1] == "cc" else [])
sim = Simulation(build_scene(cfg), "cpu"); sim.prime()
for f in range(int(sys.argv[2])):
    sim.step_frame()
lq = sim.liquid; n = lq.active_count()
x = lq.x.numpy()[:n]; v = lq.v.numpy()[:n]; s = np.linalg.norm(v, axis=1)
age = lq.drip_age.numpy()[:n]; m = lq.mass.numpy()[:n]; r = lq.radius.numpy()[:n]
cx = sim.cloth.x.numpy()
print("n", n, "speed pct 50/99/99.9/max", np.percentile(s, [50, 99, 99.9]).round(2), s.max().round(2))
idx = np.argsort(-s)[:12]
m0 = float(np.median(m))
for i in idx:
    d = np.sqrt(((cx - x[i]) ** 2).sum(1)).min()
    print(f"i {i} speed {s[i]:.2f} v {v[i].round(2)} x {x[i].round(3)} drip_age {age[i]:.3f} m/m0 {m[i]/m0:.3f} r {r[i]*1000:.2f}mm cloth_dist {d*1000:.1f}mm")
print("count >5 m/s:", int((s > 5).sum()), " >3 m/s:", int((s > 3).sum()), " drips among >3:", int(((s > 3) & (age >= 0)).sum()))
