#!/usr/bin/env python3
"""Issue 14 tables. Usage: scripts/controllers.py [path/to/grid_sim] [--seeds N] [--first-seed K] [--skip-fidelity]

1. Controller table: fixed-cycle, max-pressure, priority-pass (tau 0.8) and pressure-pass (its
   shipped timing and tau) at flows 100-350, gamma 0.2, paper rules (project metrics), seeds 1..N
   (default 10); delays are means over seeds of per-run medians [s/km], TTT / throughput /
   outflow / max occupied red means over seeds. --first-seed K runs seeds K..K+N-1 instead
   (e.g. 101 for seeds the shipped timing was not tuned on; the fidelity part always uses 1..N). The goal columns compare pressure-pass with
   max-pressure: entitled <= -40 %, all <= 0 %, non-entitled <= +15 %.
2. Fidelity table (--rules reference, reference metric definitions): every Priority Pass cell of
   shared/reference/data/delay_table_sample.csv (flows 100 and 250, the only flows the reference
   folder gives; three groups per cell: entitled, non-entitled, all medians, mean over seeds) and
   the max-pressure / fixed-cycle total-travel-time optima of controller_optima.csv at flows
   50-400 (median over seeds of per-run median delay, as the reference aggregates them); share of
   values within 15 % of the reference.
Prints markdown."""
import csv, io, json, os, statistics, subprocess, sys

args = [a for a in sys.argv[1:]]
seeds = 10
if "--seeds" in args:
    i = args.index("--seeds")
    seeds = int(args[i + 1])
    del args[i:i + 2]
first = 1
if "--first-seed" in args:
    i = args.index("--first-seed")
    first = int(args[i + 1])
    del args[i:i + 2]
skip_fid = "--skip-fidelity" in args
args = [a for a in args if a != "--skip-fidelity"]
B = args[0] if args else "target/release/grid_sim"
REF = os.path.join(os.path.dirname(os.path.abspath(__file__)), "../../../shared/reference/data")


def run(ctl, flow, rules="paper", extra=(), first_seed=None):
    cmd = [B, "run", "--controller", ctl, "--flow", str(flow), "--gamma", "0.2", "--rules", rules,
           "--seeds", str(seeds), "--first-seed", str(first if first_seed is None else first_seed)] + list(extra)
    return json.loads(subprocess.run(cmd, capture_output=True, text=True, check=True).stdout)


def pct(a, b):
    return 100.0 * (a / b - 1.0)


print(f"### Controllers (paper rules, gamma 0.2, seeds {first}-{first + seeds - 1}, means over seeds)\n")
print("| flow | controller | t_min/t_auc or t_f1/t_f2 | tau | all | entitled | non-ent. | entitled vs MP | all vs MP | non-ent. vs MP | TTT [s] | passages/h | outflow/h | max occupied red [s] | goals |")
print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
all_ok = True
for flow in [100, 150, 200, 250, 300, 350]:
    res = {}
    for ctl in ["fixed", "max-pressure", "priority-pass", "pressure-pass"]:
        res[ctl] = run(ctl, flow)
    mp = res["max-pressure"]["metrics"]["delay_s_per_km"]["all"]["median"]
    for ctl, d in res.items():
        m = d["metrics"]
        dd = m["delay_s_per_km"]
        c = d["config"]
        timing = f"{c['t_f1_s']:g}/{c['t_f2_s']:g}" if ctl == "fixed" else f"{c['t_min_s']:g}/{c['t_auc_s']:g}"
        a, e, n = dd["all"]["median"], dd["entitled"]["median"], dd["non_entitled"]["median"]
        goals = ""
        if ctl == "pressure-pass":
            ok = pct(e, mp) <= -40 and pct(a, mp) <= 0 and pct(n, mp) <= 15
            all_ok &= ok
            goals = "met" if ok else "MISSED"
        tau = f"{c['tau']:g}" if ctl in ("priority-pass", "pressure-pass") else "-"
        print(f"| {flow} | {ctl} | {timing} | {tau} | {a:.2f} | {e:.2f} | {n:.2f} | {pct(e, mp):+.1f} % | {pct(a, mp):+.1f} % | {pct(n, mp):+.1f} % | "
              f"{m['total_travel_time_s']:,.0f} | {m['passages_per_h']:,.0f} | {m['outflow_veh_per_h']:,.0f} | {max(p['metrics']['max_red_occupied_s'] for p in d['per_seed']):.0f} | {goals} |", flush=True)
print(f"\npressure-pass goals at every flow: {'met' if all_ok else 'NOT met'}\n")

if skip_fid:
    sys.exit(0)

print(f"### Fidelity (--rules reference, seeds 1-{seeds})\n")
ref = {}
for r in csv.DictReader(open(os.path.join(REF, "delay_table_sample.csv"))):
    ref[(float(r["flow_veh_h"]), float(r["gamma"]), float(r["tau"]))] = r
gam = sorted({k[1] for k in ref if k[1] > 0})
tau = sorted({k[2] for k in ref if k[1] > 0})
out = subprocess.run([B, "sweep", "--flows", "100,250", "--gammas", ",".join(f"{g:g}" for g in gam),
                      "--taus", ",".join(f"{t:g}" for t in tau), "--rules", "reference", "--seeds", str(seeds),
                      "--out", "-"], capture_output=True, text=True, check=True).stdout
errs, worst = [], []
by_flow = {}
for o in csv.DictReader(io.StringIO(out)):
    k = (float(o["flow_veh_h"]), float(o["gamma"]), float(o["tau"]))
    if k not in ref or k[1] == 0:
        continue
    for col in ["pp_median_delay_s_per_km", "npp_median_delay_s_per_km", "all_median_delay_s_per_km"]:
        a, b = float(o[col]), float(ref[k][col])
        e = abs(a / b - 1)
        errs.append(e)
        by_flow.setdefault(k[0], []).append(e)
        worst.append((e, k, col, a, b))
worst.sort(reverse=True)
print("| Priority Pass cells (delay_table_sample.csv) | cell-groups | within 15 % | median abs. diff | max abs. diff |")
print("|---|---|---|---|---|")
for f, es in sorted(by_flow.items()):
    print(f"| flow {f:g} | {len(es)} | {100 * sum(x <= 0.15 for x in es) / len(es):.1f} % | {100 * statistics.median(es):.1f} % | {100 * max(es):.1f} % |")
print(f"| all | {len(errs)} | {100 * sum(x <= 0.15 for x in errs) / len(errs):.1f} % | {100 * statistics.median(errs):.1f} % | {100 * max(errs):.1f} % |")
print("\nworst cell-groups:")
for w in worst[:6]:
    print(f"* flow {w[1][0]:g} gamma {w[1][1]:g} tau {w[1][2]:g} {w[2]}: ours {w[3]:.2f}, reference {w[4]:.2f} ({100 * (w[3] / w[4] - 1):+.1f} %)")

print("\n| benchmark (controller_optima.csv, TTT optimum) | flow | ours median delay | reference | diff | ours completion | reference |")
print("|---|---|---|---|---|---|---|")
n_ok = n = 0
for r in csv.DictReader(open(os.path.join(REF, "controller_optima.csv"))):
    if r["objective"] != "totaltraveltime":
        continue
    f = int(r["flow_vehph_per_entrance"])
    if f > 400:
        continue
    c = {"fixed_cycle": "fixed", "max_pressure": "max-pressure"}[r["controller"]]
    d = run(c, f, rules="reference", first_seed=1)
    med = statistics.median(p["metrics"]["delay_s_per_km"]["all"]["median"] for p in d["per_seed"])
    comp = statistics.median(p["metrics"]["completion_rate"] for p in d["per_seed"])
    rmed = float(r["delay_all_median_spkm"])
    diff = med / rmed - 1
    n += 1
    n_ok += abs(diff) <= 0.15
    print(f"| {c} | {f} | {med:.2f} | {rmed:.2f} | {100 * diff:+.1f} % | {comp:.3f} | {float(r['completion_rate']):.3f} |", flush=True)
print(f"\nbenchmark values within 15 %: {n_ok} of {n}")
