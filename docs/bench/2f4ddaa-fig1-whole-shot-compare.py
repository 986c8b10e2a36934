"""Compare the whole-shot runs of `ae8c731-gpu-fig1-whole-shot.py` (twenty-first session):

    python docs/bench/2f4ddaa-fig1-whole-shot-compare.py DIR

reads every DIR/*.json of that script; prints each run's frame times (the script's wall time
per frame, host reads included), a row of the ledger, sag and speeds at chosen frames, and each
run against the one tagged s20 (20 substeps, the serial order): the largest differences of the
lowest and centre cloth node, of the absorbed mass (a fraction of the final), the particles
and absorbed mass at the end, self-intersections, the density error and the ledger error.
Output of the H200 runs: 2f4ddaa-h200-fig1-whole-shot-compare.txt."""
import json, sys, glob, os
import numpy as np
d = sys.argv[1]
runs = {}
for f in sorted(glob.glob(d + "/*.json")):
    j = json.load(open(f))
    if isinstance(j, dict) and "rows" in j:
        runs[j["tag"]] = j
for tag, j in runs.items():
    r = j["rows"]
    ms = np.array([x["ms"] for x in r])
    print(f"{tag:6s} subs {j['substeps']} wall {j['wall_s']:.1f}s  ms/frame all median {np.median(ms):.1f} mean {ms.mean():.1f}  f9-20 median {np.median(ms[8:20]):.1f}  f21-90 median {np.median(ms[20:]):.1f}")
keys = ["cloth_y_min", "cloth_y_centre", "ledger_absorbed", "particles", "cloth_v_max", "liquid_v_max", "self_intersections", "solve_density_error_max"]
base = runs.get("s20")
for fr in (10, 11, 12, 15, 20, 30, 45, 60, 75, 90):
    line = f"f{fr:3d} "
    for tag, j in runs.items():
        x = j["rows"][fr - 1]
        line += f"| {tag}: y {x['cloth_y_min']:.3f} yc {x['cloth_y_centre']:.3f} abs {x['ledger_absorbed']:.3f} n {x['particles']} cv {x['cloth_v_max']:.1f} lv {x['liquid_v_max']:.1f} si {x['self_intersections']} "
    print(line)
if base:
    for tag, j in runs.items():
        if tag == "s20": continue
        a = np.array([[x["cloth_y_min"], x["cloth_y_centre"], x["ledger_absorbed"], x["particles"]] for x in base["rows"]])
        b = np.array([[x["cloth_y_min"], x["cloth_y_centre"], x["ledger_absorbed"], x["particles"]] for x in j["rows"]])
        dy = np.abs(a[:, 0] - b[:, 0]); dc = np.abs(a[:, 1] - b[:, 1]); da = np.abs(a[:, 2] - b[:, 2]) / max(a[:, 2].max(), 1e-9)
        print(f"{tag} vs s20: ymin diff max {dy.max()*100:.2f} cm (f{dy.argmax()+1}), f21-90 max {dy[20:].max()*100:.2f} cm; centre diff max {dc.max()*100:.2f} cm; absorbed diff max {da.max()*100:.2f} % of final (f{da.argmax()+1}); particles end {int(a[-1,3])} vs {int(b[-1,3])}; absorbed end {a[-1,2]:.3f} vs {b[-1,2]:.3f}; max self-int {max(x['self_intersections'] for x in j['rows'])}; dens err max {max(x['solve_density_error_max'] for x in j['rows'])*100:.3f} %; ledger err max {max(x['ledger_error'] for x in j['rows']):.2e}")
