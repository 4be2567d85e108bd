"""crl's imports point down: no cycle, no edge to a higher layer of ``crl.import_layers``, and
every module placed in a layer.

The graph is read from the source with ``ast``: every ``import`` and ``from ... import``
anywhere in a file (inside functions and ``try`` blocks too), relative ones resolved. Importing
``crl.a.b.c`` also runs the ``__init__`` of ``crl.a`` and ``crl.a.b``, so those count as edges
too (unless the importer is inside that package already). Modules named by a string at run
time (``importlib.import_module``, ``policy.entry``, the suite registry) are not edges.
"""
from __future__ import annotations

import ast
from pathlib import Path

from crl.import_layers import FORBIDDEN_EDGES, IMPORT_LAYERS, layer_of

CRL = Path(__file__).resolve().parents[1] / "crl"

# module -> [(imported module, "file:line"), ...]
Graph = dict[str, list[tuple[str, str]]]


def module_files(root: Path) -> dict[str, Path]:
    """{dotted module name: file} of every .py file of the package at ``root``."""
    out = {}
    for f in sorted(root.rglob("*.py")):
        parts = list(f.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = f
    return out


def _known(name: str, modules) -> str | None:
    """``name`` or its longest prefix that is a module of ours (``crl.x.attr`` -> ``crl.x``)."""
    parts = name.split(".")
    while parts:
        if ".".join(parts) in modules:
            return ".".join(parts)
        parts.pop()
    return None


def import_graph(root: Path = CRL) -> Graph:
    """Every import edge between the modules of the package at ``root``."""
    files = module_files(root)
    top = root.name
    graph: Graph = {m: [] for m in files}
    for mod, f in files.items():
        package = mod if f.name == "__init__.py" else mod.rpartition(".")[0]
        targets: list[tuple[str, int]] = []
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            if isinstance(node, ast.Import):
                targets += [(a.name, node.lineno) for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")
                    base = base[:len(base) - (node.level - 1)]
                    base = ".".join(base + ([node.module] if node.module else []))
                else:
                    base = node.module or ""
                for a in node.names:   # `from pkg import submodule` imports the submodule
                    sub = f"{base}.{a.name}"
                    targets.append((sub if sub in files else base, node.lineno))
        for name, line in targets:
            if name != top and not name.startswith(top + "."):
                continue
            target = _known(name, files)
            if target is None:
                continue
            # the packages whose __init__ the import runs, then the module itself
            parts = target.split(".")
            chain = [".".join(parts[:i]) for i in range(2, len(parts))] + [target]
            for t in chain:
                inside = mod == t or mod.startswith(t + ".")
                if t != mod and (t == target or not inside):
                    edge = (t, f"{f.relative_to(root.parent)}:{line}")
                    if edge not in graph[mod]:
                        graph[mod].append(edge)
    return graph


def find_cycles(graph: Graph) -> list[list[str]]:
    """One cycle ``[a, b, ..., a]`` per strongly connected component that has one (the
    shortest through the component's first module; :func:`cycle_members` lists the rest)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    comps: list[list[str]] = []

    def strongconnect(v: str) -> None:   # Tarjan's algorithm
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w, _ in graph.get(v, []):
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1 or any(w == v for w, _ in graph.get(v, [])):
                comps.append(comp)

    for v in sorted(graph):
        if v not in index:
            strongconnect(v)
    cycles = []
    for comp in comps:   # the shortest cycle through the component's first module (BFS)
        members, start = set(comp), sorted(comp)[0]
        parent: dict[str, str] = {}
        frontier = [start]
        while frontier and start not in parent:
            nxt = []
            for v in frontier:
                for w in sorted(w for w, _ in graph[v] if w in members):
                    if w not in parent:
                        parent[w] = v
                        nxt.append(w)
            frontier = nxt
        path = [start]
        while path[-1] != start or len(path) == 1:
            path.append(parent[path[-1]])
        cycles.append(path[::-1])
    return cycles


def cycle_members(graph: Graph, cycle: list[str]) -> list[str]:
    """Every module on some cycle with ``cycle``'s first module (its strongly connected
    component), sorted."""
    def reach(v, edges):
        seen, todo = {v}, [v]
        while todo:
            for w in edges.get(todo.pop(), []):
                if w not in seen:
                    seen.add(w)
                    todo.append(w)
        return seen

    fwd = {a: [b for b, _ in es] for a, es in graph.items()}
    back: dict[str, list[str]] = {}
    for a, bs in fwd.items():
        for b in bs:
            back.setdefault(b, []).append(a)
    return sorted(reach(cycle[0], fwd) & reach(cycle[0], back))


def _where(graph: Graph, a: str, b: str) -> str:
    return next(loc for t, loc in graph[a] if t == b)


def describe_cycle(graph: Graph, cycle: list[str]) -> str:
    """``a -> b (file:line) -> ... -> a`` for a failure message."""
    return " -> ".join([cycle[0]] + [f"{b} ({_where(graph, a, b)})" for a, b in zip(cycle, cycle[1:])])


def upward_edges(graph: Graph, layers: dict[str, int], names: list[str]) -> list[str]:
    """Every edge from a module to a module of a higher layer, as a failure message line."""
    out = []
    for a in sorted(graph):
        for b, loc in graph[a]:
            if a in layers and b in layers and layers[b] > layers[a]:
                out.append(f"{a} (layer {names[layers[a]]!r}) imports {b} (layer {names[layers[b]]!r}) at {loc}")
    return out


def forbidden_edges(graph: Graph, rules) -> list[str]:
    """Every edge that a FORBIDDEN_EDGES rule names, as a failure message line."""
    def inside(m, pkg):
        return m == pkg or m.startswith(pkg + ".")

    out = []
    for a in sorted(graph):
        for b, loc in graph[a]:
            for src, dst, exempt, why in rules:
                if inside(a, src) and inside(b, dst) and a not in exempt:
                    out.append(f"{a} imports {b} at {loc}: {why}")
    return out


NAMES = [name for name, _ in IMPORT_LAYERS]


def test_every_module_has_a_layer_and_every_layer_row_exists():
    graph, layers = import_graph(), layer_of()
    unplaced = sorted(set(graph) - set(layers))
    assert not unplaced, f"modules in no layer of crl.import_layers.IMPORT_LAYERS: {unplaced}"
    stale = sorted(set(layers) - set(graph))
    assert not stale, f"IMPORT_LAYERS names modules that do not exist: {stale}"
    twice = sorted(m for m in layers if sum(m in mods for _, mods in IMPORT_LAYERS) > 1)
    assert not twice, f"modules in more than one layer: {twice}"


def test_no_import_cycle():
    graph = import_graph()
    cycles = find_cycles(graph)
    assert not cycles, "import cycles:\n" + "\n".join(
        f"{describe_cycle(graph, c)}\n  (modules on cycles with it: {', '.join(cycle_members(graph, c))})"
        for c in cycles)


def test_imports_point_down():
    bad = upward_edges(import_graph(), layer_of(), NAMES)
    assert not bad, "imports of a higher layer:\n" + "\n".join(bad)


def test_no_forbidden_edge():
    bad = forbidden_edges(import_graph(), FORBIDDEN_EDGES)
    assert not bad, "forbidden imports:\n" + "\n".join(bad)


def test_the_graph_sees_local_relative_and_package_imports():
    graph = {a: [b for b, _ in edges] for a, edges in import_graph().items()}
    assert "crl.policies.checkpoint" in graph["crl.policies.vla"]        # from .checkpoint import
    assert "crl.rollout" in graph["crl.methods.sft"]                      # from ..rollout import
    assert "crl.policies" in graph["crl.rollout"]                        # runs policies/__init__
    assert "crl.policies.base" in graph["crl.rollout"]
    assert "crl.grpo" in graph["crl.trainer"]                            # from . import grpo


# --------------------------------------------------------------------------- the checker itself

def _synthetic(tmp_path: Path, files: dict[str, str]) -> Graph:
    for rel, text in files.items():
        p = tmp_path / "pkg" / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return import_graph(tmp_path / "pkg")


def test_the_checker_catches_a_cycle_hidden_in_a_function(tmp_path):
    graph = _synthetic(tmp_path, {
        "__init__.py": "",
        "low.py": "def f():\n    from .high import g\n",
        "high.py": "from . import low\n",
        "sub/__init__.py": "",
        "sub/leaf.py": "import pkg.low\n",
    })
    cycles = find_cycles(graph)
    assert cycles == [["pkg.high", "pkg.low", "pkg.high"]]
    assert cycle_members(graph, cycles[0]) == ["pkg.high", "pkg.low"]
    msg = describe_cycle(graph, cycles[0])
    assert "pkg.low (pkg/high.py:1)" in msg and "pkg.high (pkg/low.py:2)" in msg, msg


def test_the_checker_catches_an_upward_edge_and_a_forbidden_one(tmp_path):
    graph = _synthetic(tmp_path, {
        "__init__.py": "",
        "low.py": "try:\n    from pkg.high import g\nexcept ImportError:\n    pass\n",
        "high.py": "from .low import f\n",
        "net.py": "from .sims import env\n",
        "sims.py": "",
    })
    layers = {"pkg": 0, "pkg.low": 0, "pkg.sims": 0, "pkg.high": 1, "pkg.net": 1}
    bad = upward_edges(graph, layers, ["bottom", "top"])
    assert bad == ["pkg.low (layer 'bottom') imports pkg.high (layer 'top') at pkg/low.py:2"], bad
    assert not find_cycles({m: [e for e in es if m != "pkg.low"] for m, es in graph.items()})
    rules = [("pkg.net", "pkg.sims", (), "no")]
    assert forbidden_edges(graph, rules) == ["pkg.net imports pkg.sims at pkg/net.py:1: no"]
    assert forbidden_edges(graph, [("pkg.net", "pkg.sims", ("pkg.net",), "no")]) == []
