"""Mutation check of the test suite: small deliberate errors in the physics, one at a time.

Each mutation is applied to a temporary copy of the repository (jaxspark/, tests/, scripts/,
docs/, README.md and the project files: the working tree is never edited), then a subset of
the default suite (``-m "not slow"``) relevant to the mutated code runs on the copy
(``--full``: the whole default suite instead). A mutation is *caught* when pytest fails.
Writes docs/benchmarks/mutations.json: per mutation the file, the edit, the tests run, caught
or not, pytest's exit code, the wall time and the first failing test.

    python scripts/mutations.py                 # all mutations, relevant subsets
    python scripts/mutations.py --only drag_sign attachment_x1.01
    python scripts/mutations.py --full          # the whole default suite per mutation
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OUT = os.path.join(ROOT, "docs", "benchmarks", "mutations.json")

# name: (file, exact old text, new text, relevant tests)
MUTATIONS = {
    "drag_sign": (
        "jaxspark/transport.py",
        "v1 = v0 * jnp.exp(-x)[:, None]",
        "v1 = v0 * jnp.exp(x)[:, None]",
        ["tests/test_transport.py", "tests/test_step.py"],
    ),
    "laplacian_factor_2": (
        "jaxspark/sph_engine.py",
        "flux = 2.0 * dkj * F * (counts[pg.k] * volumes[pg.j] - counts[pg.j] * volumes[pg.k])",
        "flux = 4.0 * dkj * F * (counts[pg.k] * volumes[pg.j] - counts[pg.j] * volumes[pg.k])",
        ["tests/test_sph.py", "tests/test_step_validation.py"],
    ),
    "ring_kernel_parameter_1e-4": (
        "jaxspark/field/axisym.py",
        "kc = jnp.sqrt(d2 / s2)\n",
        "kc = jnp.sqrt(d2 / s2) * (1.0 + 1e-4)\n",
        ["tests/test_field_axisym.py"],
    ),
    "attachment_x1.01": (
        "jaxspark/chemistry/air.py",
        'return _join(td, "eta2_105Td", low, 8.889e-26 * td + 2.567e-23, published)',
        'return 1.01 * _join(td, "eta2_105Td", low, 8.889e-26 * td + 2.567e-23, published)',
        ["tests/test_chemistry_air.py", "tests/test_step_validation.py"],
    ),
    "four_pi_eps0_dropped": (
        "jaxspark/field/pair.py",
        'return 1.0 / ((2.0 if geometry == "2d" else 4.0) * math.pi * EPS0)',
        'return 1.0 / ((2.0 if geometry == "2d" else 1.0) * EPS0)',
        ["tests/test_field_direct.py"],
    ),
    "ionisation_derivative_stopped": (
        "jaxspark/chemistry/air.py",
        '    t = _floor(td)\n    return _join(\n        td, "alpha_150Td",',
        '    t = __import__("jax").lax.stop_gradient(_floor(td))\n    return _join(\n        td, "alpha_150Td",',
        ["tests/test_coefficients_smooth.py"],
    ),
    "axis_reflection_removed": (
        "jaxspark/step.py",
        "            pos = pos.at[:, 0].set(jnp.abs(pos[:, 0]))\n",
        "",
        ["tests/test_axis_reflection.py", "tests/test_step_validation.py"],
    ),
}

COPY = ("jaxspark", "tests", "scripts", "docs", "notebooks", "README.md", "pyproject.toml",
        "pytest.ini", "setup.cfg", "conftest.py")


def _copy_tree(dst: str) -> None:
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".pytest_cache")
    for name in COPY:
        src = os.path.join(ROOT, name)
        if os.path.isdir(src):
            shutil.copytree(src, os.path.join(dst, name), ignore=ignore)
        elif os.path.isfile(src):
            shutil.copy2(src, os.path.join(dst, name))


def run_one(name: str, full: bool, timeout: float) -> dict:
    path, old, new, tests = MUTATIONS[name]
    with tempfile.TemporaryDirectory(prefix=f"jaxspark-mut-{name}-") as tmp:
        _copy_tree(tmp)
        target = os.path.join(tmp, path)
        text = open(target, encoding="utf-8").read()
        if text.count(old) != 1:
            return dict(name=name, file=path, old=old, new=new, tests=tests, caught=None,
                        error=f"mutation site found {text.count(old)} times (expected 1)")
        with open(target, "w", encoding="utf-8") as fh:
            fh.write(text.replace(old, new))
        try:  # a mutation that breaks the syntax would be "caught" by any test: refuse it
            compile(text.replace(old, new), path, "exec")
        except SyntaxError as exc:
            return dict(name=name, file=path, old=old, new=new, tests=tests, caught=None,
                        error=f"the mutated file does not compile: {exc}")
        sel = ["tests"] if full else tests
        env = dict(os.environ, PYTHONPATH=tmp, XLA_FLAGS="--xla_cpu_multi_thread_eigen=false")
        cmd = [sys.executable, "-m", "pytest", *sel, "-x", "-q", "-m", "not slow",
               "-p", "no:cacheprovider"]
        t0 = time.time()
        try:
            p = subprocess.run(cmd, cwd=tmp, env=env, capture_output=True, text=True,
                               timeout=timeout)
            rc, out = p.returncode, p.stdout + p.stderr
        except subprocess.TimeoutExpired as e:
            rc, out = None, (e.stdout or b"").decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
        wall = time.time() - t0
    failed = re.findall(r"^FAILED (\S+)", out, flags=re.M)
    return dict(name=name, file=path, old=old, new=new, tests=sel, full=full,
                caught=(rc not in (0, None)) if rc is not None else None,
                returncode=rc, wall_s=round(wall, 1), first_failure=failed[0] if failed else None,
                note="timed out" if rc is None else None)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", default=None, help="mutation names (default: all)")
    ap.add_argument("--full", action="store_true", help="the whole default suite per mutation")
    ap.add_argument("--timeout", type=float, default=3600.0, help="seconds per mutation")
    ap.add_argument("--out", default=OUT)
    a = ap.parse_args(argv)
    names = a.only or list(MUTATIONS)
    unknown = [n for n in names if n not in MUTATIONS]
    if unknown:
        ap.error(f"unknown mutations {unknown}; known: {list(MUTATIONS)}")
    old = {}
    if os.path.isfile(a.out):
        try:
            old = {r["name"]: r for r in json.load(open(a.out))["mutations"]}
        except (ValueError, KeyError, TypeError):
            old = {}
    for n in names:
        r = run_one(n, a.full, a.timeout)
        old[n] = r
        print(f"{n:32s} caught={r['caught']} ({r.get('wall_s')} s) {r.get('first_failure') or r.get('error') or ''}",
              flush=True)
        os.makedirs(os.path.dirname(a.out), exist_ok=True)
        rows = [old[k] for k in MUTATIONS if k in old]
        with open(a.out, "w") as fh:
            json.dump({"description": "scripts/mutations.py: deliberate physics errors, one at a "
                       "time, on a temporary copy; caught = the selected default tests fail",
                       "mutations": rows}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
