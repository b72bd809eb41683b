#!/usr/bin/env python3
"""Side-by-side validation tables: grid_sim (--rules reference) vs the files in
shared/reference/validation/. Usage: scripts/validate.py [path/to/grid_sim] [path/to/validation]
Prints markdown. FC/MP rows of the paper file are medians over seeds, PP rows means over seeds;
ours use the same statistic over seeds 1..10."""
import csv, json, os, statistics, subprocess, sys

B = sys.argv[1] if len(sys.argv) > 1 else "target/release/grid_sim"
V = sys.argv[2] if len(sys.argv) > 2 else os.path.join(os.path.dirname(__file__), "../../../shared/reference/validation")
CTL = {"fixed_cycle": "fixed", "max_pressure": "max-pressure", "priority_pass": "priority-pass"}

def run(ctl, flow, seeds, gamma=0.2, tau=0.8):
    cmd = [B, "run", "--controller", ctl, "--flow", str(flow), "--rules", "reference", "--gamma", str(gamma), "--tau", str(tau)]
    cmd += ["--seeds", str(seeds)] if isinstance(seeds, int) else ["--seed", str(seeds[0])]
    return json.loads(subprocess.run(cmd, capture_output=True, text=True, check=True).stdout)

def g(m, path):
    for p in path.split("."):
        m = m[p]
    return m

def stat(d, path, how):
    xs = [g(p["metrics"], path) for p in d["per_seed"]]
    xs = [x for x in xs if x is not None]
    return statistics.median(xs) if how == "median_over_seeds" else statistics.mean(xs)

def pct(a, b):
    return f"{100*(a/b-1):+.1f}%" if b else ""

def fmt(x, nd=2):
    return f"{x:,.{nd}f}"

print("### paper_reference_flow100_250.csv (10 seeds; ours: seeds 1-10, same seed statistic)\n")
cols = [("delay all mean", "delay_s_per_km.all.mean", "delay_all_mean_s_per_km", 2),
        ("delay all median", "delay_s_per_km.all.median", "delay_all_median_s_per_km", 2),
        ("entitled mean", "delay_s_per_km.entitled.mean", "delay_ent_mean_s_per_km", 2),
        ("entitled median", "delay_s_per_km.entitled.median", "delay_ent_median_s_per_km", 2),
        ("non-ent. mean", "delay_s_per_km.non_entitled.mean", "delay_nonent_mean_s_per_km", 2),
        ("non-ent. median", "delay_s_per_km.non_entitled.median", "delay_nonent_median_s_per_km", 2),
        ("passages/h", "passages_per_h", "passages_per_h", 0),
        ("queue", "mean_queue_veh", "avg_queue_veh", 1),
        ("completion", "completion_rate", "completion_rate", 3),
        ("TTT [s]", "total_travel_time_s", "total_travel_time_s", 0)]
print("| controller | flow | statistic | " + " | ".join(c[0] + " ours / ref (diff)" for c in cols) + " |")
print("|" + "---|" * (3 + len(cols)))
for r in csv.DictReader(open(os.path.join(V, "paper_reference_flow100_250.csv"))):
    if r["seed_statistic"] == "std_over_seeds":
        continue
    if r["controller"] == "priority_pass" and r["seed_statistic"] != "mean_over_seeds":
        continue
    d = run(CTL[r["controller"]], int(r["flow_veh_h"]), 10)
    cells = []
    for name, path, rc, nd in cols:
        if not r[rc]:
            cells.append("–")
            continue
        a, b = stat(d, path, r["seed_statistic"]), float(r[rc])
        cells.append(f"{fmt(a, nd)} / {fmt(b, nd)} ({pct(a, b)})")
    print(f"| {r['controller']} | {r['flow_veh_h']} | {r['seed_statistic']} | " + " | ".join(cells) + " |")

print("\n### sumo_reference_runs.csv (one run each; ours: same seed number, independent random streams)\n")
cols2 = [("delay all", "delay_s_per_km.all.mean", "delay_all_mean_s_per_km", 2),
         ("entitled", "delay_s_per_km.entitled.mean", "delay_ent_mean_s_per_km", 2),
         ("non-ent.", "delay_s_per_km.non_entitled.mean", "delay_nonent_mean_s_per_km", 2),
         ("passages/h", "passages_per_h", "passages_per_h", 0),
         ("TTT", "total_travel_time_s", "total_travel_time_s", 0),
         ("queue", "mean_queue_veh", "avg_queue_veh", 1),
         ("completion", "completion_rate", "completion_rate", 3),
         ("state changes/signal-h", "phase_switches_per_intersection_h", "state_changes_per_signal_h", 0),
         ("mean green", "mean_green_s", "green_run_mean_s", 2),
         ("mean red", "mean_red_s", "red_run_mean_s", 2),
         ("max red", "max_red_s", "red_run_max_s", 0)]
print("| controller | flow | seed | " + " | ".join(c[0] + " ours / ref" for c in cols2) + " |")
print("|" + "---|" * (3 + len(cols2)))
for r in csv.DictReader(open(os.path.join(V, "sumo_reference_runs.csv"))):
    d = run(CTL[r["controller"]], int(r["flow_veh_h"]), [int(r["seed"])])
    m = d["metrics"]
    cells = []
    for name, path, rc, nd in cols2:
        a, b = g(m, path), float(r[rc])
        cells.append(f"{fmt(a, nd)} / {fmt(b, nd)}")
    print(f"| {r['controller']} | {r['flow_veh_h']} | {r['seed']} | " + " | ".join(cells) + " |")
