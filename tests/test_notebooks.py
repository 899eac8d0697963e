"""The notebooks (notebooks/*.py, jupytext percent format, the source of truth) run end to end
at a small size (JAXSPARK_NOTEBOOK_SMALL=1), and their committed .ipynb twins are in sync with
them and carry no outputs.

Each notebook is executed with nbclient in a kernel of *this* Python (a kernelspec written to a
temporary JUPYTER_PATH whose argv is sys.executable), so a fresh ``pip install -e ".[test]"``
is all it needs. The notebooks of this module run one after the other in one kernel (started
once: a kernel start and the imports cost seconds each time); before each notebook the kernel's
namespace is cleared (``%reset -f``), its figures closed and its working directory set, so a
notebook still sees none of another's names. Compiled programs are kept across notebooks, as in
one interactive session: the leader-tip scene is compiled once for notebooks 01 and 05.

Regenerate the .ipynb after editing a .py:  ``jupytext --to ipynb notebooks/NN_name.py``
(or ``jupytext --sync`` on the pair). A failing cell fails the test with the cell's traceback.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
jupytext = pytest.importorskip("jupytext")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

ROOT = Path(__file__).resolve().parents[1]
NB_DIR = ROOT / "notebooks"
NOTEBOOKS = ("01_leader_tip", "02_fields_and_kernels", "03_chemistry", "04_calibration",
             "05_ensembles", "06_speed_vs_accuracy", "07_streamer")
#: notebooks whose small-size run is in the slow set (several compiled rollouts of a 2-D
#: bounded scene: minutes on the shared 2 cores)
SLOW_NOTEBOOKS = ("07_streamer",)
KERNEL = "jaxspark-test-python"
CELL_TIMEOUT_S = 900  # a hang, not a budget: the budget (< 60 s each on 2 idle cores) is measured


def _cells(nb) -> list:
    return [(c.cell_type, c.source.strip()) for c in nb.cells]


@pytest.fixture(scope="module")
def kernel_env(tmp_path_factory):
    """A kernelspec for sys.executable on a private JUPYTER_PATH and the small-size switch;
    restored afterwards."""
    base = tmp_path_factory.mktemp("jupyter")
    spec = base / "kernels" / KERNEL
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "jaxspark tests", "language": "python"}))
    env = {"JUPYTER_PATH": str(base) + os.pathsep + os.environ.get("JUPYTER_PATH", ""),
           "JAXSPARK_NOTEBOOK_SMALL": "1",
           "MPLBACKEND": "module://matplotlib_inline.backend_inline"}
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    yield env
    for k, v in old.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture(scope="module")
def kernel(kernel_env):
    """One kernel manager for the module's notebooks (the kernel starts with the first one)."""
    from jupyter_client.manager import AsyncKernelManager
    from nbclient.util import run_sync

    km = AsyncKernelManager(kernel_name=KERNEL)
    yield km
    if km.has_kernel:
        run_sync(km.shutdown_kernel)(now=False)
        run_sync(km.cleanup_resources)()


#: run first in the shared kernel: a clean namespace, no open figures, ``cwd`` as directory
_FRESH = """%reset -f
import os as _os, matplotlib.pyplot as _plt
_plt.close("all"); _os.chdir({cwd!r}); del _os, _plt"""


def execute(path: Path, cwd: Path, km):
    """Run the notebook at ``path`` in ``cwd`` in the kernel of ``km`` (after a clean-up cell,
    :data:`_FRESH`); returns the executed notebook without that cell."""
    nb = nbformat.read(path, as_version=4)
    nb.cells.insert(0, nbformat.v4.new_code_cell(_FRESH.format(cwd=str(cwd))))
    client = nbclient.NotebookClient(nb, km=km, kernel_name=KERNEL, timeout=CELL_TIMEOUT_S,
                                     resources={"metadata": {"path": str(NB_DIR)}})
    try:
        client.execute()
    finally:
        if client.kc is not None:
            client.kc.stop_channels()
    fresh = nb.cells.pop(0)
    assert not [o for o in fresh.outputs if o.output_type == "error"], fresh.outputs
    return nb


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_ipynb_in_sync_with_its_py_source_and_without_outputs(name):
    """The committed .ipynb has exactly the cells jupytext makes from the .py (types and
    sources), no outputs and no execution counts."""
    py, ipynb = NB_DIR / f"{name}.py", NB_DIR / f"{name}.ipynb"
    assert py.exists() and ipynb.exists(), (py, ipynb)
    fresh = jupytext.read(py)
    stored = nbformat.read(ipynb, as_version=4)
    assert _cells(stored) == _cells(fresh), (
        f"{ipynb.name} is out of date with {py.name}: run `jupytext --to ipynb notebooks/{py.name}`")
    for c in stored.cells:
        if c.cell_type == "code":
            assert c.outputs == [] and c.execution_count is None, f"{ipynb.name} holds outputs"
    nbformat.validate(stored)


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in SLOW_NOTEBOOKS
                                  else n for n in NOTEBOOKS])
def test_notebook_runs_at_small_size(name, kernel):
    """Every cell runs without error and the notebook shows at least one figure."""
    nb = execute(NB_DIR / f"{name}.ipynb", NB_DIR, kernel)
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    assert any(o.output_type in ("display_data", "execute_result") and "image/png" in o.get("data", {})
               for o in outputs), f"{name}: no figure shown"


def test_speed_accuracy_notebook_draws_a_present_study(kernel, tmp_path):
    """06 draws the charts of a speed_accuracy.json in the layout scripts/speed_accuracy.py
    writes (plain charts, leader 'quantities', precision 'problems'): run in a directory that
    holds such a file, it shows one chart per entry and lists each Pareto front."""
    bench = tmp_path / "docs" / "benchmarks"
    bench.mkdir(parents=True)
    chart = lambda title: {"title": title, "error": "p99 relative error",  # noqa: E731
                           "points": [{"label": "a", "wall_s": 0.1, "error": 1e-2},
                                      {"label": "b", "wall_s": 1.0, "error": 1e-5},
                                      {"label": "c", "wall_s": 2.0, "error": 1e-3}],
                           "pareto": [0, 1], "pareto_labels": ["a", "b"]}
    doc = {"description": "test", "quick": True, "machine": {"cpu_count": 2},
           "charts": {"field": chart("field"),
                      "leader": {"quantities": {"total_power_W": chart("leader")}},
                      "precision": {"problems": {"chemistry": chart("f32")}, "failed": []}},
           "stability": {"chemistry": {"theory_euler_limit": 2.0}}}
    (bench / "speed_accuracy.json").write_text(json.dumps(doc))
    nb = execute(NB_DIR / "06_speed_vs_accuracy.ipynb", tmp_path, kernel)
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs
                   if o.output_type == "stream")
    for key in ("field", "leader: total_power_W", "precision: chemistry"):
        assert f"{key}" in text and "Pareto front: a, b" in text, text
    assert "stability: {" in text and "cost: not measured" in text
