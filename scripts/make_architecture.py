"""Write docs/architecture.md: the layer diagram of the jaxspark package, from its import graph.

    python scripts/make_architecture.py            # (re)write docs/architecture.md
    python scripts/make_architecture.py --check    # exit 1 if the file is out of date

The import graph is read from the source with ``ast`` (no module is imported): every ``import``
and ``from ... import`` statement, at module level and inside functions, relative and absolute,
plus ``importlib.import_module("jaxspark...")`` calls with a literal name. tests/test_layers.py
loads this file and checks the same graph (no cycle, no scene-specific import from a generic
module, no cross-module import of an underscore name, every module placed in a layer).
"""

from __future__ import annotations

import argparse
import ast
import fnmatch
import os
import sys
from typing import Dict, Iterable, List, NamedTuple, Optional, Set, Tuple

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGE = "jaxspark"
OUTPUT = os.path.join(ROOT, "docs", "architecture.md")

#: layers, lowest first: (name, what it holds, module patterns). A module belongs to the first
#: layer with a matching pattern (fnmatch on the dotted name).
LAYERS: Tuple[Tuple[str, str, Tuple[str, ...]], ...] = (
    ("core", "units, geometry, kernels, the particle state, input checks",
     ("jaxspark._version", "jaxspark._checks", "jaxspark._dispatch", "jaxspark.units", "jaxspark.geometry", "jaxspark.kernels",
      "jaxspark.validate", "jaxspark.observables", "jaxspark.state", "jaxspark.capacity")),
    ("numerics", "SPH sums, neighbour lists, radial profiles, the electric field (free space, "
     "and the bounded mesh field of a scene)",
     ("jaxspark.sph", "jaxspark.sph_engine", "jaxspark.sph_axis",
      "jaxspark.neighbors", "jaxspark.profiles", "jaxspark.field",
      "jaxspark.field.*", "jaxspark.field._mesh_inputs", "jaxspark.bounded", "jaxspark.rz_maps")),
    ("physics", "transport coefficients, chemistry, particle refinement, photoionisation",
     ("jaxspark.transport", "jaxspark.chemistry", "jaxspark.chemistry.*", "jaxspark.refine",
      "jaxspark.chemistry_coupling", "jaxspark.products", "jaxspark.photo")),
    ("scene", "what a run compiles (Scene) and how it starts and ends (Setup, stop criteria)",
     ("jaxspark.scene", "jaxspark.setup", "jaxspark.stop")),
    ("step", "one pure time step (with the bounded-domain field and wall rules it uses)",
     ("jaxspark.step", "jaxspark.walls")),
    ("diagnostics", "whole-system diagnostics of a state or of a run file",
     ("jaxspark.diagnostics", "jaxspark.readback")),
    ("scenes", "the scene registry, built-in scenes, TOML scenes",
     ("jaxspark.scenes", "jaxspark.scenes.*", "jaxspark.toml_scene")),
    ("output", "H5MD files and checkpoints, figures",
     ("jaxspark.io", "jaxspark.plot")),
    ("drivers", "the scan engine, runs, ensembles, calibration",
     ("jaxspark.scan", "jaxspark.run", "jaxspark.ensemble", "jaxspark.calibrate",
      "jaxspark.calibrate.*")),
    ("interface", "the package's public names, the command line",
     ("jaxspark", "jaxspark.cli")),
)


class Import(NamedTuple):
    """One resolved import: ``importer`` imports ``target`` (a module of the package), binding
    ``names`` from it (empty for ``import x`` / ``from pkg import submodule``) at ``line``;
    ``via``: the module the statement names (``target`` itself, or a module inside the package
    ``target`` that Python runs on the way)."""

    importer: str
    target: str
    names: Tuple[str, ...]
    line: int
    via: str


def module_files(root: str = ROOT, package: str = PACKAGE) -> Dict[str, str]:
    """{dotted module name: path} of every .py file of the package (``__init__`` -> package)."""
    out = {}
    base = os.path.join(root, package)
    for dirpath, dirnames, filenames in os.walk(base):
        dirnames[:] = sorted(d for d in dirnames if not d.startswith((".", "__")))
        for fn in sorted(filenames):
            if not fn.endswith(".py"):
                continue
            rel = os.path.relpath(os.path.join(dirpath, fn), root)[:-3].split(os.sep)
            if rel[-1] == "__init__":
                rel = rel[:-1]
            out[".".join(rel)] = os.path.join(dirpath, fn)
    return out


def _is_package(name: str, files: Dict[str, str]) -> bool:
    return files[name].endswith("__init__.py")


def _enclosing(name: str, modules: Iterable[str]) -> Optional[str]:
    """The longest module of the package that ``name`` (a dotted path) starts with."""
    mods = set(modules)
    parts = name.split(".")
    for k in range(len(parts), 0, -1):
        cand = ".".join(parts[:k])
        if cand in mods:
            return cand
    return None


def _with_parents(importer: str, target: str, modules: Set[str]) -> List[str]:
    """``target`` and the packages Python runs on the way to it, leaving out the importer's own
    ancestors (already being imported when the importer runs)."""
    own = importer.split(".")
    ancestors = {".".join(own[:k]) for k in range(1, len(own) + 1)}
    parts = target.split(".")
    chain = [".".join(parts[:k]) for k in range(1, len(parts) + 1)]
    return [m for m in chain if m in modules and m not in ancestors and m != importer]


def imports_of(name: str, files: Dict[str, str]) -> List[Import]:
    """Every import of the package's own modules made by module ``name`` (anywhere in it)."""
    with open(files[name], encoding="utf-8") as f:
        tree = ast.parse(f.read(), filename=files[name])
    modules = set(files)
    pkg = name if _is_package(name, files) else name.rpartition(".")[0]
    out: List[Import] = []

    def add(target: str, names: Tuple[str, ...], line: int):
        for m in _with_parents(name, target, modules)[:-1]:
            out.append(Import(name, m, (), line, target))  # the parent packages run on the way
        if target in modules and target != name:
            out.append(Import(name, target, names, line, target))

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name == PACKAGE or alias.name.startswith(PACKAGE + "."):
                    mod = _enclosing(alias.name, modules)
                    if mod is not None:
                        add(mod, (), node.lineno)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")
                if node.level > 1:
                    base = base[: len(base) - (node.level - 1)]
                src = ".".join(base + ([node.module] if node.module else []))
            else:
                src = node.module or ""
            if not (src == PACKAGE or src.startswith(PACKAGE + ".")):
                continue
            mod = _enclosing(src, modules)
            if mod is None:
                continue
            plain = []
            for alias in node.names:
                sub = f"{src}.{alias.name}"
                if mod == src and sub in modules:  # from package import submodule
                    add(sub, (), node.lineno)
                else:
                    plain.append(alias.name)
            if plain or mod != src:
                add(mod, tuple(plain), node.lineno)
        elif isinstance(node, ast.Call):
            fn = node.func
            called = (fn.attr if isinstance(fn, ast.Attribute) else
                      fn.id if isinstance(fn, ast.Name) else "")
            if (called == "import_module" and node.args and isinstance(node.args[0], ast.Constant)
                    and isinstance(node.args[0].value, str)
                    and node.args[0].value.startswith(PACKAGE + ".")):
                mod = _enclosing(node.args[0].value, modules)
                if mod is not None:
                    add(mod, (), node.lineno)
    return out


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def private_uses(root: str = ROOT) -> List[Import]:
    """Underscore names one module of the package takes from another: ``from .x import _y``
    and ``x._y`` with ``x`` a name bound to a module of the package (``Import.names`` = the
    private names, ``target`` = the module that defines them)."""
    files = module_files(root)
    modules = set(files)
    out: List[Import] = []
    for name in sorted(files):
        imps = imports_of(name, files)
        for imp in imps:
            bad = tuple(n for n in imp.names if _private(n))
            if bad:
                out.append(imp._replace(names=bad))
        with open(files[name], encoding="utf-8") as f:
            tree = ast.parse(f.read())
        pkg = name if _is_package(name, files) else name.rpartition(".")[0]
        alias: Dict[str, str] = {}  # local name -> module of the package
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.split(".")[0] == PACKAGE:
                        alias[a.asname or a.name.split(".")[0]] = a.name if a.asname else PACKAGE
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = pkg.split(".")
                    base = base[: len(base) - (node.level - 1)] if node.level > 1 else base
                    src = ".".join(base + ([node.module] if node.module else []))
                else:
                    src = node.module or ""
                for a in node.names:
                    if f"{src}.{a.name}" in modules:
                        alias[a.asname or a.name] = f"{src}.{a.name}"
        for node in ast.walk(tree):
            if not isinstance(node, ast.Attribute) or not _private(node.attr):
                continue
            chain, base = [], node.value
            while isinstance(base, ast.Attribute):
                chain.append(base.attr)
                base = base.value
            if not isinstance(base, ast.Name) or base.id not in alias:
                continue
            target = ".".join([alias[base.id]] + chain[::-1])
            if target in modules and target != name:
                out.append(Import(name, target, (node.attr,), node.lineno, target))
    return sorted(set(out))


def all_imports(root: str = ROOT) -> List[Import]:
    files = module_files(root)
    return [imp for name in sorted(files) for imp in imports_of(name, files)]


def import_graph(root: str = ROOT, *, ignore: Iterable[Tuple[str, str]] = ()) -> Dict[str, Set[str]]:
    """{module: set of the package's modules it imports}, all modules as keys; ``ignore``:
    (importer, module named by the statement) pairs left out, with the packages run on the way."""
    files = module_files(root)
    skip = set(ignore)
    graph: Dict[str, Set[str]] = {m: set() for m in files}
    for imp in all_imports(root):
        if (imp.importer, imp.via) not in skip:
            graph[imp.importer].add(imp.target)
    return graph


def strongly_connected(graph: Dict[str, Set[str]]) -> List[List[str]]:
    """Tarjan's strongly connected components with more than one module (or a self-import),
    each sorted, the list sorted."""
    index: Dict[str, int] = {}
    low: Dict[str, int] = {}
    stack: List[str] = []
    on: Set[str] = set()
    comps: List[List[str]] = []
    counter = [0]

    def visit(v: str):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1 or v in graph.get(v, ()):
                comps.append(sorted(comp))

    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(max(limit, 10 * len(graph) + 100))
    try:
        for v in sorted(graph):
            if v not in index:
                visit(v)
    finally:
        sys.setrecursionlimit(limit)
    return sorted(comps)


def cycle_path(graph: Dict[str, Set[str]], component: List[str]) -> List[str]:
    """One import cycle through the component's first module: [a, b, ..., a]."""
    comp = set(component)
    start = component[0]
    prev: Dict[str, Optional[str]] = {start: None}
    queue = [start]
    while queue:  # breadth first: the shortest cycle back to start
        v = queue.pop(0)
        for w in sorted(graph[v] & comp):
            if w == start:
                path = [v]
                while prev[path[-1]] is not None:
                    path.append(prev[path[-1]])
                return path[::-1] + [start]
            if w not in prev:
                prev[w] = v
                queue.append(w)
    return component + [start]  # pragma: no cover - a component always has a cycle


def layer_of(module: str) -> Optional[str]:
    for name, _, patterns in LAYERS:
        if any(fnmatch.fnmatchcase(module, p) for p in patterns):
            return name
    return None


def upward_imports(graph: Dict[str, Set[str]]) -> List[Tuple[str, str]]:
    """Edges (a, b) where module a's layer lies below module b's (placed modules only)."""
    order = [name for name, _, _ in LAYERS]
    out = []
    for a in sorted(graph):
        for b in sorted(graph[a]):
            la, lb = layer_of(a), layer_of(b)
            if la and lb and order.index(la) < order.index(lb):
                out.append((a, b))
    return out


def render(root: str = ROOT) -> str:
    """The text of docs/architecture.md."""
    graph = import_graph(root)
    order = [name for name, _, _ in LAYERS]
    members: Dict[str, List[str]] = {name: [] for name in order}
    unplaced = []
    for m in sorted(graph):
        layer = layer_of(m)
        (members[layer] if layer else unplaced).append(m)
    between: Dict[Tuple[str, str], int] = {}
    for a in graph:
        for b in graph[a]:
            la, lb = layer_of(a), layer_of(b)
            if la and lb and la != lb:
                between[(la, lb)] = between.get((la, lb), 0) + 1
    cycles = strongly_connected(graph)
    lines = [
        "# Architecture",
        "",
        "<!-- generated by scripts/make_architecture.py from the import graph; do not edit -->",
        "",
        "The modules of `jaxspark` in layers, lowest first. A module imports modules of its own",
        "layer or of lower layers only (imports inside functions count too); tests/test_layers.py",
        "checks that, that the graph has no cycle, that no module outside `jaxspark.scenes` imports",
        "a particular scene, and that no module imports another's underscore names.",
        "",
        "| layer | holds | modules |",
        "|---|---|---|",
    ]
    for name, what, _ in LAYERS:
        mods = ", ".join(f"`{m}`" for m in members[name]) or "-"
        lines.append(f"| {name} | {what} | {mods} |")
    if unplaced:
        lines.append(f"| (unplaced) | not in a layer yet | {', '.join(f'`{m}`' for m in unplaced)} |")
    lines += ["", "Imports between layers (an arrow `a --> b`: some module of `a` imports one of "
              "`b`; the label counts the module pairs):", "", "```mermaid", "flowchart TD"]
    for name, what, _ in LAYERS[::-1]:
        if members[name]:
            lines.append(f'  {name}["{name}: {what}"]')
    for (la, lb), k in sorted(between.items(), key=lambda e: (-order.index(e[0][0]),
                                                            -order.index(e[0][1]))):
        lines.append(f"  {la} -->|{k}| {lb}")
    lines += ["```", "", "What each module imports from the package:", ""]
    for name in order[::-1]:
        if not members[name]:
            continue
        lines += [f"**{name}**", ""]
        for m in members[name]:
            deps = ", ".join(f"`{b}`" for b in sorted(graph[m])) or "-"
            lines.append(f"- `{m}`: {deps}")
        lines.append("")
    upward = upward_imports(graph)
    lines.append("Imports that go up a layer: " + (", ".join(
        f"`{a}` -> `{b}`" for a, b in upward) + "." if upward else "none."))
    lines.append("")
    lines.append("Import cycles: " + ("none." if not cycles else "; ".join(
        " -> ".join(cycle_path(graph, c)) for c in cycles)))
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if docs/architecture.md is stale")
    args = ap.parse_args(argv)
    text = render()
    if args.check:
        with open(OUTPUT, encoding="utf-8") as f:
            ok = f.read() == text
        print("docs/architecture.md is " + ("up to date" if ok else "out of date"))
        return 0 if ok else 1
    with open(OUTPUT, "w", encoding="utf-8") as f:
        f.write(text)
    print(f"wrote {os.path.relpath(OUTPUT, ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
