"""fig1_full's impact on the CPU, stage by stage (nineteenth session, docs/performance.md).

    python docs/bench/5e3808f-cpu-fig1-impact-stages.py save 9              # frames 1-9, state -> /tmp/fig1_state9.npz
    python docs/bench/5e3808f-cpu-fig1-impact-stages.py stages serial|cc 2  # frames 10-11: liquid and cloth speeds after every stage
    python docs/bench/5e3808f-cpu-fig1-impact-stages.py cloth serial|cc 20  # frame 10 substep by substep: the fastest cloth nodes
    python docs/bench/5e3808f-cpu-fig1-impact-stages.py floor 0.46 11       # no cloth: the same block lands on the rigid floor at 3 m/s

Frames 1-9 are bitwise the same in both orders (eighteenth session), so one saved state serves both.
"""
import pathlib
import sys

import numpy as np
import warp as wp
import yaml

wp.config.quiet = True
from wick.pipeline.config import load_config
from wick.pipeline.scene_builder import build_scene
from wick.solver.simulation import Simulation

CFG = pathlib.Path(__file__).resolve().parents[2] / "configs/shots/fig1_full.yaml"
STATE = "/tmp/fig1_state9.npz"
what = sys.argv[1]


def sim_of(order=None, path=CFG):
    cfg = load_config(str(path), ["coupling.concurrent_cloth=true"] if order == "cc" else [])
    sim = Simulation(build_scene(cfg), "cpu")
    sim.prime()
    return cfg, sim


if what == "save":
    cfg, sim = sim_of()
    for f in range(int(sys.argv[2])):
        sim.step_frame()
    np.savez(STATE, **sim.state_dict())
elif what == "floor":  # pure DFSPH: the block, no cloth, on the floor plane
    d = yaml.safe_load(CFG.read_text())
    d.pop("cloths")
    y = float(sys.argv[2])
    d["sources"][0]["lower"][1], d["sources"][0]["upper"][1] = y, y + 0.42
    p = pathlib.Path("/tmp/fig1_floor_drop.yaml")
    p.write_text(yaml.safe_dump(d))
    cfg, sim = sim_of(path=p)
    lq = sim.liquid
    for f in range(int(sys.argv[3])):
        sim.step_frame()
        n = lq.active_count()
        x, v = lq.x.numpy()[:n], lq.v.numpy()[:n]
        s = np.linalg.norm(v, axis=1)
        print(f"frame {f + 1} ymin {x[:, 1].min():.3f} speed p50/p99/p99.9 {np.percentile(s, [50, 99, 99.9]).round(2)} "
              f"max {s.max():.2f} vy_min {v[:, 1].min():.2f} horizontal max {np.linalg.norm(v[:, [0, 2]], axis=1).max():.2f}",
              flush=True)
else:
    cfg, sim = sim_of(sys.argv[2])
    sim.load_state_dict(dict(np.load(STATE)))
    lq, cl, co = sim.liquid, sim.cloth, sim.coupler
    if what == "stages":
        class Marks:
            sub = (0, 0)

            def mark(self, name):
                n = lq.active_count()
                v = lq.v.numpy()[:n]
                s = np.linalg.norm(v, axis=1)
                print(f"f{self.sub[0] + 1} s{self.sub[1]:2d} {name:28s} liquid vmax {s.max():6.2f} n>5 {(s > 5).sum():5d} "
                      f"vy_min {v[:, 1].min():7.2f} cloth vmax {np.linalg.norm(cl.v.numpy(), axis=1).max():6.2f}")

        m = Marks()
        sim.set_profiler(m)  # eager substeps with a mark after every stage
        for f in range(int(sys.argv[3])):
            for k in range(cfg.shot.substeps):
                m.sub = (sim.frame_index, k)
                sim.substep()
            sim.coupler.flush_diffusion()
            sim.frame_index += 1
            sim.end_frame_checks()
    elif what == "cloth":
        for k in range(int(sys.argv[3])):
            sim.substep()
            v = cl.v.numpy()
            s = np.linalg.norm(v, axis=1)
            n = lq.active_count()
            lv = np.linalg.norm(lq.v.numpy()[:n], axis=1)
            print(f"substep {k}: cloth vmax {s.max():.2f} p99 {np.percentile(s, 99):.2f} nodes > 6 m/s {(s > 6).sum()} | "
                  f"liquid vmax {lv.max():.2f} | node added mass max {cl.node_added_mass.numpy().max():.4f} kg")
            for j in np.argsort(-s)[:3]:
                print(f"   node {j} x {cl.x.numpy()[j].round(3)} v {v[j].round(2)} m_a {cl.node_added_mass.numpy()[j]:.4f} "
                      f"share ratio {co.node_share_ratio.numpy()[j]:.2f}")
