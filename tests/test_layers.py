"""Layers of the package, from its import graph read with ``ast`` (scripts/make_architecture.py;
imports at module level and inside functions, relative and absolute): no import cycle, imports
go to the same or a lower layer, no module outside ``jaxspark.scenes`` imports a particular
scene, no module imports another's underscore names, docs/architecture.md is up to date."""

import importlib.util
import os
import textwrap

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_spec = importlib.util.spec_from_file_location(
    "make_architecture", os.path.join(ROOT, "scripts", "make_architecture.py"))
arch = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(arch)

#: (importer, imported module) import statements still allowed against the layer rules
ALLOWED_EDGES: set = set()

#: (importer, defining module, name) underscore names still imported across modules
ALLOWED_PRIVATE: set = set()


def _where(imports, a, b):
    lines = sorted({i.line for i in imports if i.importer == a and i.target == b})
    return f"{a} -> {b} (line {', '.join(map(str, lines))})"


def test_no_import_cycle():
    graph = arch.import_graph()
    imports = arch.all_imports()
    msgs = []
    for comp in arch.strongly_connected(graph):
        path = arch.cycle_path(graph, comp)
        steps = "; ".join(_where(imports, a, b) for a, b in zip(path, path[1:]))
        msgs.append(f"cycle {' -> '.join(path)} [{steps}] (component: {', '.join(comp)})")
    assert not msgs, "import cycles:\n" + "\n".join(msgs)


def test_every_module_is_in_a_layer():
    unplaced = [m for m in arch.module_files() if arch.layer_of(m) is None]
    assert not unplaced, (f"modules in no layer: {unplaced}; add them to LAYERS in "
                          "scripts/make_architecture.py")


def test_imports_go_down_the_layers():
    order = [name for name, _, _ in arch.LAYERS]
    bad = sorted({f"{i.importer} ({arch.layer_of(i.importer)}) -> {i.target} "
                  f"({arch.layer_of(i.target)}), line {i.line}"
                  for i in arch.all_imports()
                  if (i.importer, i.via) not in ALLOWED_EDGES
                  and arch.layer_of(i.importer) and arch.layer_of(i.target)
                  and order.index(arch.layer_of(i.importer)) < order.index(arch.layer_of(i.target))})
    assert not bad, "imports from a lower layer into a higher one:\n" + "\n".join(bad)


def test_generic_modules_import_no_particular_scene():
    bad = sorted({f"{i.importer} -> {i.target}, line {i.line}" for i in arch.all_imports()
                  if i.target.startswith("jaxspark.scenes.")
                  and not i.importer.startswith("jaxspark.scenes")
                  and (i.importer, i.via) not in ALLOWED_EDGES})
    assert not bad, "a generic module imports a particular scene:\n" + "\n".join(bad)


def test_no_underscore_names_across_modules():
    bad = sorted(f"{u.importer} takes {name} from {u.target} (line {u.line})"
                 for u in arch.private_uses() for name in u.names
                 if (u.importer, u.target, name) not in ALLOWED_PRIVATE)
    assert not bad, ("underscore names imported across modules (make them public or move them "
                     "to one internal module):\n" + "\n".join(bad))


def test_allow_lists_are_still_needed():
    """An allowance whose import is gone must be deleted (so the lists only shrink)."""
    statements = {(i.importer, i.via) for i in arch.all_imports()}
    private = {(u.importer, u.target, n) for u in arch.private_uses() for n in u.names}
    stale = sorted(ALLOWED_EDGES - statements) + sorted(ALLOWED_PRIVATE - private)
    assert not stale, f"delete these allowances from tests/test_layers.py: {stale}"


def test_architecture_doc_is_current():
    with open(arch.OUTPUT, encoding="utf-8") as f:
        assert f.read() == arch.render(), "run: python scripts/make_architecture.py"


# --- the graph builder itself, on a made-up package ----------------------------------------------
def _package(tmp_path, files):
    for rel, text in files.items():
        path = tmp_path / "jaxspark" / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text))
    return str(tmp_path)


def test_builder_sees_function_level_relative_and_absolute_imports(tmp_path):
    root = _package(tmp_path, {
        "__init__.py": "from ._v import __version__\n",
        "_v.py": "__version__ = '0'\n",
        "a.py": "def f():\n    from .sub.b import g\n    return g\n",
        "sub/__init__.py": "",
        "sub/b.py": "import jaxspark.c as c\n",
        "c.py": "def h():\n    from . import a\n    import importlib\n"
                "    return importlib.import_module('jaxspark.sub')\n",
        "d.py": "from jaxspark import a, __version__\n",
    })
    g = arch.import_graph(root)
    assert g["jaxspark.a"] == {"jaxspark.sub", "jaxspark.sub.b"}  # the package runs on the way
    assert g["jaxspark.sub.b"] == {"jaxspark.c"}
    assert g["jaxspark.c"] == {"jaxspark.a", "jaxspark.sub"}
    assert g["jaxspark.d"] == {"jaxspark", "jaxspark.a"}
    comps = arch.strongly_connected(g)
    assert comps == [["jaxspark.a", "jaxspark.c", "jaxspark.sub.b"]]
    path = arch.cycle_path(g, comps[0])
    assert path[0] == path[-1] == "jaxspark.a" and len(path) == 4
    assert all(b in g[a] for a, b in zip(path, path[1:]))
    # leaving out the one statement that closes the cycle removes it
    assert arch.strongly_connected(arch.import_graph(root, ignore={("jaxspark.c", "jaxspark.a")})) == []


def test_builder_finds_underscore_names(tmp_path):
    root = _package(tmp_path, {
        "__init__.py": "",
        "a.py": "_x = 1\ndef _f():\n    pass\n",
        "b.py": "from .a import _x\n",
        "c.py": "from . import a\ndef g():\n    return a._f()\n",
        "d.py": "import jaxspark.a\ny = jaxspark.a._x\nfrom .a import __doc__\n",
    })
    got = sorted((u.importer, u.target, u.names) for u in arch.private_uses(root))
    assert got == [("jaxspark.b", "jaxspark.a", ("_x",)), ("jaxspark.c", "jaxspark.a", ("_f",)),
                   ("jaxspark.d", "jaxspark.a", ("_x",))]


@pytest.mark.parametrize("module", ["jaxspark.run", "jaxspark.scenes.leader_tip", "jaxspark.cli"])
def test_known_modules_are_placed(module):
    assert arch.layer_of(module) is not None
