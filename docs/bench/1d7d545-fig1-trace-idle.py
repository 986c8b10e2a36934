"""Where a traced fig1_full frame leaves the GPU idle (twenty-fourth session, docs/performance.md).

    python docs/bench/1d7d545-fig1-trace-idle.py OUTDIR/trace.json.gz

Reads the Chrome trace that docs/bench/b36cae1-gpu-fig1-kernel-trace.py writes (every kernel,
memset and copy node of the replayed graphs, with its stream, start and duration) and prints:

* per stream: nodes and busy ms over the traced frames;
* the gaps above 20 us in which no node runs on any stream, summed by the pair of nodes
  around them (the node that ended last, the node that starts). A gap between a DFSPH loop's
  `set_conditional_if_handle_kernel` and the loop body's first kernel is the loop's later
  passes, which the trace does not record, not idle time;
* for each `compute_density_alpha` (the first kernel after the neighbour lists): when each of
  the two `build_neighbor_list` launches before it ended, so which list the substep waited for.
"""
import gzip
import json
import sys
from collections import defaultdict

tr = json.load(gzip.open(sys.argv[1]))
ev = [e for e in tr["traceEvents"] if e.get("ph") == "X" and e.get("cat") in ("kernel", "gpu_memset", "gpu_memcpy")]
ev.sort(key=lambda e: e["ts"])
streams = defaultdict(lambda: [0, 0.0])
for e in ev:
    s = streams[e["args"].get("stream")]
    s[0] += 1
    s[1] += e["dur"]
print("stream: nodes, busy ms")
for k, (n, t) in sorted(streams.items(), key=lambda kv: -kv[1][1]):
    print(f"  {k}: {n}, {t / 1000:.2f}")

end, prev, gaps = 0.0, None, defaultdict(lambda: [0, 0.0])
for e in ev:
    if prev is not None and e["ts"] > end + 20.0:
        g = gaps[(prev["name"][:48], e["name"][:48])]
        g[0] += 1
        g[1] += e["ts"] - end
    if e["ts"] + e["dur"] > end:
        end, prev = e["ts"] + e["dur"], e
print("idle gaps above 20 us (count, ms, node before -> node after):")
for (a, b), (n, t) in sorted(gaps.items(), key=lambda kv: -kv[1][1])[:12]:
    print(f"  {n:4d} {t / 1000:8.2f}  {a} -> {b}")

print("neighbour lists before each compute_density_alpha (us before it: end of each build, stream):")
alpha = [k for k, e in enumerate(ev) if e["name"].startswith("compute_density_alpha")]
for k in alpha[:8]:
    t0 = ev[k]["ts"]
    builds = [e for e in ev[max(0, k - 80):k] if e["name"].startswith("build_neighbor_list")][-2:]
    print("  " + ", ".join(f"{t0 - (e['ts'] + e['dur']):.1f} (dur {e['dur']:.1f}, s{e['args'].get('stream')})"
                           for e in builds))
