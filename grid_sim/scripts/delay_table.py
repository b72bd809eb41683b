#!/usr/bin/env python3
"""Compare a grid_sim sweep CSV (made with --rules reference) with data/delay_table_sample.csv.
Usage: scripts/delay_table.py ours.csv [reference.csv]"""
import csv, os, statistics, sys
ref_path = sys.argv[2] if len(sys.argv) > 2 else os.path.join(os.path.dirname(__file__), "../../../shared/reference/data/delay_table_sample.csv")
ref = {(float(r['flow_veh_h']), float(r['gamma']), float(r['tau'])): r for r in csv.DictReader(open(ref_path))}
errs, worst = [], []
for o in csv.DictReader(open(sys.argv[1])):
    k = (float(o['flow_veh_h']), float(o['gamma']), float(o['tau']))
    if k not in ref:
        continue
    for col in ['pp_median_delay_s_per_km', 'npp_median_delay_s_per_km', 'all_median_delay_s_per_km']:
        a, b = float(o[col]), float(ref[k][col])
        e = a / b - 1
        errs.append(abs(e))
        worst.append((abs(e), k, col, a, b))
worst.sort(reverse=True)
print(f"cells {len(errs)//3}, values {len(errs)}: median |diff| {100*statistics.median(errs):.1f} %, max {100*max(errs):.1f} %, within 15 %: {100*sum(e <= 0.15 for e in errs)/len(errs):.1f} %")
for w in worst[:8]:
    print(f"  {100*w[0]:.1f} %  flow {w[1][0]:g} gamma {w[1][1]:g} tau {w[1][2]:g} {w[2]}: ours {w[3]:.2f} ref {w[4]:.2f}")
