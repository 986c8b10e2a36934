"""fig1_full (with "full" as the third argument; else at half resolution) on the CPU, serial vs concurrent cloth: what is left, absorbed, killed, the sag."""
import sys, json, time
import numpy as np
import warp as wp
wp.config.quiet = True
from wick.pipeline.config import load_config
from wick.pipeline.scene_builder import build_scene
from wick.solver.simulation import Simulation
cc = sys.argv[1] == "cc"; frames = int(sys.argv[2])
ov = [] if "full" in sys.argv else ["liquid.particle_radius=0.01", "liquid.capacity=16000", "cloths.0.grid.resolution=[61,61]"]
if cc: ov.append("coupling.concurrent_cloth=true")
cfg = load_config(str(__import__("pathlib").Path(__file__).resolve().parents[2] / "configs/shots/fig1_full.yaml"), ov)
sim = Simulation(build_scene(cfg), "cpu"); sim.prime()
rows = []
t0 = time.time()
for f in range(frames):
    sim.step_frame()
    led = sim.ledger(); cx = sim.cloth.x.numpy(); n = sim.liquid.active_count()
    v = sim.liquid.v.numpy()[:n]
    x = sim.liquid.x.numpy()[:n]
    v = sim.liquid.v.numpy()[:n]
    drip = sim.liquid.drip_age.numpy()[:n] >= 0.0
    # below the cloth: under the lowest cloth node within 3 cm in (x, z) (the hammock spans +-0.6 m)
    near_y = np.empty(n, np.float32)
    for a in range(0, n, 1000):
        d2 = ((x[a:a + 1000, None, [0, 2]] - cx[None, :, [0, 2]]) ** 2).sum(-1)
        near_y[a:a + 1000] = cx[np.argmin(d2, axis=1), 1]
    under = (np.abs(x[:, 0]) < 0.58) & (np.abs(x[:, 2]) < 0.58) & (x[:, 1] < near_y - 0.03)
    r = dict(frame=f + 1, n=n, under_nodrip=int((under & ~drip).sum()), under_drip=int((under & drip).sum()),
             floor=int((x[:, 1] < 0.05).sum()), high=int((x[:, 1] > 1.2).sum()), ymax=float(x[:, 1].max()),
             side=int(((np.abs(x[:, 0]) > 1.3) | (np.abs(x[:, 2]) > 1.3)).sum()),
             vup=float(v[:, 1].max()) if n else 0.0, low=float(cx[:, 1].min()), centre=float(np.median(cx[:, 1])),
             vmax=float(np.linalg.norm(v, axis=1).max()) if n else 0.0,
             **{k: float(led[k]) for k in led if isinstance(led[k], (int, float))})
    rows.append(r)
    print(json.dumps(r), flush=True)
print("wall", time.time() - t0, file=sys.stderr)
