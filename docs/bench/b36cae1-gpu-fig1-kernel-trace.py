"""fig1_full's kernels as the CUDA graphs replay them (twenty-second session, docs/performance.md).

`wick bench --kernels` times kernels in eager frames, with CUDA events around every launch:
small kernels read 8-20 us there, and the device loops run all their passes (no-ops after
the loop ended, but timed). This script instead traces the timed path itself, graph replay,
with PyTorch's profiler (CUPTI), which records every kernel node of a replayed graph with its
real start and duration on its stream.

    python docs/bench/b36cae1-gpu-fig1-kernel-trace.py OUTDIR [key=value ...]

Environment: WICK_WARMUP (frames before the trace, default 10: the trace starts in the impact),
WICK_TRACE_FRAMES (frames traced, default 2).

Prints, per traced frame: wall time, the kernels' summed time, the time at least one kernel
ran (the union of their intervals) and the idle rest; per kernel: time per frame, launches per
frame, mean us per launch. Writes OUTDIR/trace-summary.json and OUTDIR/trace.json.gz (the
Chrome trace, for chrome://tracing or Perfetto).
"""
import gzip
import json
import os
import re
import sys
import time
from collections import defaultdict

import torch
import warp as wp

wp.config.quiet = True
from wick.pipeline.config import load_config
from wick.pipeline.scene_builder import build_scene
from wick.solver.simulation import Simulation

outdir = sys.argv[1]
sets = sys.argv[2:]
os.makedirs(outdir, exist_ok=True)
cfg = load_config("configs/shots/fig1_full.yaml", sets)
dev = "cuda:0"
warmup = int(os.environ.get("WICK_WARMUP", "10"))
nframes = int(os.environ.get("WICK_TRACE_FRAMES", "2"))
torch.zeros(1, device="cuda")  # the profiler's context first
sim = Simulation(build_scene(cfg), dev)
sim.prime()
for _ in range(warmup):
    sim.step_frame()
wp.synchronize_device(dev)
walls = []
with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CUDA]) as prof:
    for _ in range(nframes):
        t0 = time.perf_counter()
        sim.step_frame()
        wp.synchronize_device(dev)
        walls.append(1000.0 * (time.perf_counter() - t0))
path = os.path.join(outdir, "trace.json")
prof.export_chrome_trace(path)
with open(path) as f:
    trace = json.load(f)
with open(path, "rb") as f, gzip.open(path + ".gz", "wb") as g:
    g.write(f.read())
os.remove(path)
ev = [e for e in trace.get("traceEvents", []) if e.get("ph") == "X" and e.get("cat") in ("kernel", "gpu_memcpy", "gpu_memset")]
ev.sort(key=lambda e: e["ts"])


def base(name):
    name = re.sub(r"_[0-9a-f]{8}(_cuda_kernel_forward)?$", "", name)
    return name.replace("_cuda_kernel_forward", "")


tot, cnt = defaultdict(float), defaultdict(int)
streams = defaultdict(float)
for e in ev:
    k = base(e["name"])
    tot[k] += e["dur"]
    cnt[k] += 1
    streams[e.get("args", {}).get("stream", -1)] += e["dur"]
busy, end = 0.0, -1e30
for e in ev:  # the union of the kernels' intervals
    s, t = e["ts"], e["ts"] + e["dur"]
    if s > end:
        busy += t - s
        end = t
    elif t > end:
        busy += t - end
        end = t
span = (ev[-1]["ts"] + ev[-1]["dur"] - ev[0]["ts"]) if ev else 0.0
summed = sum(tot.values())
print(f"traced frames {nframes} after {warmup}; wall ms per frame {[round(w, 2) for w in walls]}")
print(f"kernels {len(ev) / nframes:.0f} per frame; summed {summed / 1000 / nframes:.2f} ms per frame; "
      f"busy (union) {busy / 1000 / nframes:.2f}; first-to-last span {span / 1000 / nframes:.2f}; "
      f"idle in the span {(span - busy) / 1000 / nframes:.2f} ms per frame")
print("streams (ms per frame):", {str(k): round(v / 1000 / nframes, 2) for k, v in streams.items()})
rows = sorted(((k, tot[k] / 1000 / nframes, cnt[k] / nframes, tot[k] / cnt[k]) for k in tot), key=lambda r: -r[1])
for k, ms, c, us in rows:
    print(f"{ms:7.3f} ms/frame {c:7.1f} /frame {us:7.1f} us  {k}")
json.dump(dict(sets=sets, card=torch.cuda.get_device_name(0), warmup=warmup, frames=nframes, wall_ms=walls,
               kernels_per_frame=len(ev) / nframes, summed_ms_per_frame=summed / 1000 / nframes,
               busy_ms_per_frame=busy / 1000 / nframes, span_ms_per_frame=span / 1000 / nframes,
               streams_ms_per_frame={str(k): v / 1000 / nframes for k, v in streams.items()},
               kernels=[dict(kernel=k, ms_per_frame=ms, launches_per_frame=c, us_mean=us) for k, ms, c, us in rows]),
          open(os.path.join(outdir, "trace-summary.json"), "w"), indent=1)
