"""scripts/speed_accuracy.py --quick into a tmp dir: the JSON structure, every chart's Pareto
front non-empty and consistent (no front point dominated by any point; every other point
dominated by a front point), and the figures written. No timing assertions.

The default test runs the cheap sections (chemistry, precision); the slow one runs every section.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(ROOT, "scripts", "speed_accuracy.py")
_spec = importlib.util.spec_from_file_location("speed_accuracy", SCRIPT)
sa = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(sa)


def _charts(node):
    """Every {"points": [...], "pareto": [...]} dict below node."""
    if isinstance(node, dict):
        if "points" in node and "pareto" in node:
            yield node
        for v in node.values():
            yield from _charts(v)


def _dominates(a, b):
    return (a["wall_s"] <= b["wall_s"] and a["error"] <= b["error"]
            and (a["wall_s"] < b["wall_s"] or a["error"] < b["error"]))


def check_chart(chart):
    pts = chart["points"]
    front = chart["pareto"]
    assert front, chart["title"]
    assert chart["pareto_labels"] == [pts[i]["label"] for i in front]
    for p in pts:
        assert {"label", "wall_s", "error"} <= set(p)
    finite = [i for i, p in enumerate(pts) if np.isfinite(p["wall_s"]) and np.isfinite(p["error"])]
    for i in front:
        assert i in finite and not any(_dominates(pts[j], pts[i]) for j in finite)
    for i in set(finite) - set(front):
        assert any(_dominates(pts[j], pts[i]) for j in front), pts[i]["label"]
    times = [pts[i]["wall_s"] for i in front]
    assert times == sorted(times)


def test_pareto_front_on_known_points():
    """(1, 5), (2, 3), (3, 4), (4, 1), (2, 3) again, (nan, 0): front = (1, 5), both (2, 3)
    (neither strictly dominates the other), (4, 1); (3, 4) is dominated, nan is never on it."""
    t = [1, 2, 3, 4, 2, np.nan]
    e = [5, 3, 4, 1, 3, 0]
    assert sa.pareto_front(t, e) == [0, 1, 4, 3]


def _run(tmp_path, sections):
    cmd = [sys.executable, SCRIPT, "--quick", "--repeat", "1", "--sections", sections,
           "--out-dir", str(tmp_path)]
    subprocess.run(cmd, check=True, cwd=ROOT, timeout=1800)
    with open(tmp_path / "docs" / "benchmarks" / "speed_accuracy.json") as fh:
        return json.load(fh)


def test_quick_chemistry_and_precision(tmp_path):
    out = _run(tmp_path, "chemistry,precision")
    assert {"machine", "charts", "section_wall_s", "quick"} <= set(out) and out["quick"]
    assert {"cpu_count", "platform", "jax", "date"} <= set(out["machine"])
    charts = list(_charts(out["charts"]))
    assert len(charts) >= 2
    for c in charts:
        check_chart(c)
    chem = out["charts"]["chemistry"]
    assert {p["method"] for p in chem["points"]} >= {"rosenbrock", "exponential", "euler"}
    prec = out["charts"]["precision"]["problems"]["chemistry"]
    assert {p["dtype"] for p in prec["points"]} == {"float32", "float64"}
    figs = os.listdir(tmp_path / "docs" / "figures")
    assert {"speed_accuracy_chemistry.png", "speed_accuracy_precision.png"} <= set(figs)


@pytest.mark.slow
def test_quick_all_sections(tmp_path):
    pytest.importorskip("pytreegrav")  # the field chart's peer library (bench extra)
    out = _run(tmp_path, ",".join(sa.SECTIONS))
    for name in ("field", "transport", "chemistry", "leader", "precision"):
        assert name in out["charts"], name
    for c in _charts(out["charts"]):
        check_chart(c)
    assert set(out["charts"]["leader"]["quantities"]) == {"total_power_W", "centre_power_density_W_cm3"}
    assert {"rows"} <= set(out["cost"]) and "full" in out["cost"]["rows"]
    assert {"chemistry", "dielectric", "linear_drift", "softening", "tree", "sph", "float32"} <= set(out["stability"])
    figs = set(os.listdir(tmp_path / "docs" / "figures"))
    want = {f"speed_accuracy_{k}.png" for k in ("field", "transport", "chemistry", "leader", "precision")}
    assert want | {"step_cost_per_physics.png", "stability_map.png"} <= figs
