#!/usr/bin/env python3
"""List the longest Rust functions of the workspace (lines from `fn` to its closing brace).

    python3 .ci/long-functions.py [N]      # the N longest (default 15)
"""
import os, re, sys

def functions(path):
    lines = open(path).read().split("\n")
    out = []
    for i, line in enumerate(lines):
        m = re.match(r"\s*(pub(\([a-z]+\))?\s+)?(async\s+)?fn\s+([a-z_0-9]+)", line)
        if not m:
            continue
        depth, started = 0, False
        for j in range(i, len(lines)):
            code = re.sub(r'"([^"\\]|\\.)*"', '""', lines[j].split("//")[0])
            depth += code.count("{") - code.count("}")
            if "{" in code:
                started = True
            if started and depth <= 0:
                out.append((j - i + 1, m.group(4), path, i + 1))
                break
            if not started and code.rstrip().endswith(";"):
                break
    return out

def main():
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 15
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    found = []
    for crate in ("backend/src", "grid_sim/src", "market_sim/src"):
        for dirpath, _, files in os.walk(os.path.join(root, crate)):
            for f in files:
                if f.endswith(".rs"):
                    found += functions(os.path.join(dirpath, f))
    for length, name, path, line in sorted(found, reverse=True)[:n]:
        print(f"{length:5d}  {name}  {os.path.relpath(path, root)}:{line}")

main()
