#!/usr/bin/env python3
"""Print each crate's graph of top-level modules (who imports whom through `crate::`) and its
cycles (strongly connected components of more than one module). A folder module counts as one.

    python3 .ci/module-graph.py [--check]     # --check: exit 1 when a crate has a cycle
"""
import os, re, sys

CRATES = {"backend": "backend/src", "grid_sim": "grid_sim/src", "market_sim": "market_sim/src"}

def modules(src):
    mods = {}
    for name in sorted(os.listdir(src)):
        path = os.path.join(src, name)
        if name.endswith(".rs") and name not in ("lib.rs", "main.rs"):
            mods[name[:-3]] = [path]
        elif os.path.isdir(path) and name != "bin":
            files = []
            for root, _, fs in os.walk(path):
                files += [os.path.join(root, f) for f in fs if f.endswith(".rs")]
            if os.path.exists(path + ".rs"):
                files.append(path + ".rs")
            mods[name] = files
    return mods

def uses(text, names):
    found = set()
    text = re.sub(r"//[^\n]*", "", text)
    for m in re.finditer(r"crate::(\{[^}]*\}|[a-z_][a-z0-9_]*)", text):
        g = m.group(1)
        if g.startswith("{"):
            for part in re.split(r"[,\s]+", g.strip("{}")):
                head = part.split("::")[0].strip()
                if head in names:
                    found.add(head)
        elif g in names:
            found.add(g)
    return found

def sccs(graph):
    index, low, stack, on, out, i = {}, {}, [], set(), [], [0]
    def visit(v):
        index[v] = low[v] = i[0]; i[0] += 1; stack.append(v); on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w); low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop(); on.discard(w); comp.append(w)
                if w == v: break
            out.append(sorted(comp))
    sys.setrecursionlimit(10000)
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out

def main():
    check = "--check" in sys.argv
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    bad = False
    for crate, src in CRATES.items():
        mods = modules(os.path.join(root, src))
        graph = {}
        for m, files in mods.items():
            deps = set()
            for f in files:
                deps |= uses(open(f).read(), mods)
            deps.discard(m)
            graph[m] = deps
        cycles = [c for c in sccs(graph) if len(c) > 1]
        print(f"## {crate}: {len(mods)} modules, {sum(len(d) for d in graph.values())} edges, {len(cycles)} cycle(s)")
        for m in sorted(graph):
            print(f"  {m} -> {', '.join(sorted(graph[m])) or '-'}")
        for c in cycles:
            print(f"  CYCLE ({len(c)} modules): {' '.join(c)}")
            bad = True
    if check and bad:
        sys.exit(1)

main()
