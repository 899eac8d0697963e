"""README.md stays true: every dotted jaxspark name it cites exists, every module file of its
module table exists, its Python API example runs (at its own tiny size), and its generated
tables match docs/benchmarks/*.json (scripts/make_readme_tables.py, which must never crash on
missing or malformed files)."""

from __future__ import annotations

import importlib
import json
import re
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
sys.path.insert(0, str(ROOT / "scripts"))
import make_readme_tables as mrt  # noqa: E402

DOTTED = sorted(set(re.findall(r"`(jaxspark(?:\.\w+)+)`", README)))


def resolve(dotted: str):
    """Import the longest importable module prefix of ``dotted``, then getattr the rest."""
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ModuleNotFoundError:
            continue
        for name in parts[i:]:
            obj = getattr(obj, name)  # AttributeError: the README names something missing
        return obj
    raise ModuleNotFoundError(dotted)


def test_readme_cites_names():
    """The architecture map is not empty (the parser below really sees it)."""
    assert len(DOTTED) >= 20, DOTTED
    for must in ("jaxspark.field.electric_field", "jaxspark.chemistry.air.morrow_lowke",
                 "jaxspark.step.make_step", "jaxspark.run.rollout"):
        assert must in DOTTED


@pytest.mark.parametrize("dotted", DOTTED)
def test_every_dotted_name_in_the_readme_exists(dotted):
    assert resolve(dotted) is not None


def test_module_table_files_exist():
    """Every `name.py` / `dir/` in the README's module table is a file / folder of jaxspark/."""
    table = README[README.index("| module | job |"):]
    table = table[:table.index("\n\n")]
    first = [row.split("|")[1] for row in table.splitlines()[2:]]
    names = [n for cell in first for n in re.findall(r"`([\w/]+(?:\.py)?/?)`", cell)]
    assert len(names) >= 15, names
    for n in names:
        assert (ROOT / "jaxspark" / n).exists(), n


def test_readme_example_runs():
    """The block after <!-- readme:example api --> runs as written. Its gradient of the log
    electron count with respect to the log ionisation multiplier equals the analytic nu_i t
    (fixed dt, no space charge: N_e = N_e0 exp((k_i nu_i - nu_a) t); rtol 1e-8), and its
    vmapped field and position gradient have the documented shapes."""
    m = re.search(r"<!-- readme:example api -->\n```python\n(.*?)```", README, re.S)
    assert m, "README: the Python API example block is missing its marker"
    ns: dict = {"__name__": "readme_example"}
    exec(compile(m.group(1), "README.md:api", "exec"), ns)  # noqa: S102
    g = float(ns["grads"]["chemistry"]["ionization"])
    t = float(ns["result"].observables["time"][-1])
    assert t == pytest.approx(5e-10, rel=1e-12)
    assert g == pytest.approx(ns["nu_i"] * t, rel=1e-8)
    assert ns["E"].shape == (8, 100, 3) and ns["dx"].shape == (100, 3)


def test_readme_tables_are_up_to_date():
    """Regenerating the tables from docs/benchmarks/*.json changes nothing; if this fails run
    ``python scripts/make_readme_tables.py``."""
    names = [m.group("name") for m in mrt.BLOCK.finditer(README)]
    assert set(names) == set(mrt.TABLES), names
    assert mrt.update(README) == README, "README tables are stale: python scripts/make_readme_tables.py"


def test_generator_is_idempotent_and_tolerates_missing_and_malformed_files(tmp_path):
    """No files: every table says "not measured". Files with the wrong keys or types, or not
    json at all: no exception, and a second pass changes nothing."""
    once = mrt.update(README, str(tmp_path))
    assert mrt.update(once, str(tmp_path)) == once
    for name in mrt.TABLES:
        assert mrt.render(name, str(tmp_path)).startswith(mrt.NOT_MEASURED), name
    bad = {"field_direct.json": {"timings": [{"n": "x"}, 3], "targets": [1]},
           "tree.json": {"rows": {"a": 1}},
           "step.json": {"rows": [{"share": None}]},
           "chemistry.json": {"equal_error_speedup": [{"settings": None}]},
           "ensemble.json": [1, 2],
           "grad.json": {"cost": {"rows": [None, {"T": "?"}]}},
           "leader_tip.json": {"results": {"46": {"stats": {"total_power_W": {"mean": None}}}}},
           "speed_accuracy.json": {"charts": {"field": {"points": [{"wall_s": "a"}], "pareto": [9]}}},
           "validation.json": {"checks": [{"passed": None}]}}
    for f, doc in bad.items():
        (tmp_path / f).write_text(json.dumps(doc))
    (tmp_path / "neighbors.json").write_text("{not json")
    for name in mrt.TABLES:
        assert isinstance(mrt.render(name, str(tmp_path)), str)
    once = mrt.update(README, str(tmp_path))
    assert mrt.update(once, str(tmp_path)) == once


def test_generator_check_mode(tmp_path):
    """--check exits 1 on a stale README and 0 after a rewrite."""
    readme = tmp_path / "README.md"
    readme.write_text("x\n<!-- tables:begin field -->\nold\n<!-- tables:end field -->\n")
    args = ["--readme", str(readme), "--bench", str(tmp_path)]
    assert mrt.main(args + ["--check"]) == 1
    assert mrt.main(args) == 0
    assert mrt.main(args + ["--check"]) == 0
    assert "not measured" in readme.read_text()


def test_every_repository_path_in_the_readme_exists():
    """Backticked repository paths (jaxspark/, scripts/, examples/, notebooks/, tests/, docs/
    except the generated docs/benchmarks/ files) exist."""
    paths = sorted(set(re.findall(r"`((?:jaxspark|scripts|examples|notebooks|tests|docs)/[\w./-]+)`", README)))
    paths = [p for p in paths if not p.startswith("docs/benchmarks/") and "*" not in p]
    assert len(paths) >= 5, paths
    for p in paths:
        assert (ROOT / p.split("::")[0]).exists(), p
