#!/usr/bin/env python3
"""The import graph of src/: which top-level module's code names which other's (`use crate::x`,
`crate::x::...` paths; doc comments and `#[cfg(test)] mod tests` left out), and its circles.

    python3 scripts/import_graph.py            # the layers and any circle
    python3 scripts/import_graph.py --edges    # every edge, with the files that make it
    python3 scripts/import_graph.py --check    # exit 1 if modules import each other in a circle

A circle is a strongly connected set of top-level modules (`catalogue`, `stage`, ...); the
files that take part are those whose imports run along one of its edges. docs/architecture.md
("Layers") shows this script's output.
"""
import argparse
import collections
import os
import re
import sys

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "src")


def code_of(text):
    """The text without comments and without the unit tests at the end of a file."""
    cut = re.search(r"^#\[cfg\(test\)\]\s*\n\s*mod tests\b", text, flags=re.M)
    if cut:
        text = text[:cut.start()]
    return "\n".join(line for line in text.splitlines() if not line.lstrip().startswith("//"))


def top_module(path):
    """src/catalogue/sqlite/mod.rs -> catalogue; src/solar.rs -> solar."""
    relative = os.path.relpath(path, ROOT)
    return relative.split(os.sep)[0].removesuffix(".rs")


def edges():
    """{(from, to): {file, ...}} between different top-level modules."""
    found = collections.defaultdict(set)
    for folder, _, files in os.walk(ROOT):
        for name in files:
            if not name.endswith(".rs"):
                continue
            path = os.path.join(folder, name)
            source = top_module(path)
            if source in ("main", "lib"):
                continue
            with open(path) as f:
                code = code_of(f.read())
            for target in re.findall(r"\bcrate::([a-z_][a-z0-9_]*)", code):
                if target != source:
                    found[(source, target)].add(os.path.relpath(path, os.path.join(ROOT, "..")))
    return found


def circles(graph):
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on_stack, result, counter = {}, {}, [], set(), [], [0]
    nodes = sorted({a for a, _ in graph} | {b for _, b in graph})
    successors = collections.defaultdict(list)
    for a, b in graph:
        successors[a].append(b)

    def visit(node):
        index[node] = low[node] = counter[0]
        counter[0] += 1
        stack.append(node)
        on_stack.add(node)
        for nxt in successors[node]:
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in on_stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            component = []
            while True:
                top = stack.pop()
                on_stack.discard(top)
                component.append(top)
                if top == node:
                    break
            if len(component) > 1:
                result.append(sorted(component))

    for node in nodes:
        if node not in index:
            visit(node)
    return result


def layers(graph):
    """Each module's depth: 0 for those importing no other module, else 1 + the deepest it imports."""
    successors = collections.defaultdict(set)
    nodes = {a for a, _ in graph} | {b for _, b in graph}
    for a, b in graph:
        successors[a].add(b)
    depth = {}

    def of(node, seen=()):
        if node in depth:
            return depth[node]
        if node in seen:
            return 0
        depth_here = 1 + max((of(n, seen + (node,)) for n in successors[node]), default=-1)
        depth[node] = depth_here
        return depth_here

    for node in nodes:
        of(node)
    by_depth = collections.defaultdict(list)
    for node, d in depth.items():
        by_depth[d].append(node)
    return [sorted(by_depth[d]) for d in sorted(by_depth)]


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--edges", action="store_true", help="every edge with the files that make it")
    parser.add_argument("--check", action="store_true", help="exit 1 if there is a circle")
    args = parser.parse_args()
    graph = edges()
    found = circles(graph)
    if args.edges:
        for (a, b), files in sorted(graph.items()):
            print(f"{a} -> {b}: {', '.join(sorted(files))}")
        print()
    for depth, modules in enumerate(layers(graph)):
        print(f"layer {depth}: {', '.join(modules)}")
    if not found:
        print("no circle")
        return 0
    for component in found:
        members = set(component)
        files = sorted({f for (a, b), fs in graph.items() if a in members and b in members for f in fs})
        print(f"circle of {len(component)} modules ({', '.join(component)}) through {len(files)} files:")
        for f in files:
            print(f"  {f}")
    return 1 if args.check else 0


if __name__ == "__main__":
    sys.exit(main())
