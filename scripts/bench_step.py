"""Benchmark of the composed step: wall time per step against N (axisym), direct and tree field,
with the share of field / SPH / chemistry / update. Writes docs/benchmarks/step.json.

The scene: axisymmetric (r, z) box, electrons (Morrow-Lowke drift and diffusion), positive
and negative ions (drift), air_morrow_lowke chemistry (conservative coupling, exponential
integrator), space charge with the cubic-kernel-softened ring field, an external point charge.
Particles uniform in the (r, z) box (ring weighting not applied: a benchmark, not physics),
h = 1.3 x the (r, z) spacing. Per step (Strang split, Euler transport): 3 environment
evaluations (field + SPH densities), 1 chemistry solve, 2 transport stages (SPH diffusion).

Timings are medians of ``--repeats`` calls after compilation, on a machine shared with other
jobs (numbers vary ~2x run to run). Sizes are bounded so the whole run takes a few minutes:
``--max-seconds`` stops growing N for a method once one step exceeds it.

    /work/venv/bin/python scripts/bench_step.py [--sizes 1000 3000 10000 30000 100000]

``--coupling``: the cost of the chemistry coupling instead (Solver.chemistry_coupling
"conservative": kernel-weighted scatter onto the other species' particles, against
"kernel_local": products within the host's support, jaxspark.products, with spawning from free
slots), on the same scene and state: per N the median of the reaction integration alone
(chemistry.integrate), of the whole chemistry stage per coupling (stage - integration = the
coupling's own cost) and of one whole step per coupling. Writes the key ``chemistry_coupling``
of the --out json and leaves its other keys as they are.

    /work/venv/bin/python scripts/bench_step.py --coupling [--sizes 1000 3000 10000]
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass

import jax

jax.config.update("jax_enable_x64", True)
import numpy as np  # noqa: E402

from jaxspark import units  # noqa: E402
from jaxspark.scene import ExternalField, ParticleSpecies, Scene, Solver, Transport  # noqa: E402
from jaxspark.state import make_state  # noqa: E402
from jaxspark import step as stepmod  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _bench as B  # noqa: E402

L = 0.01  # m: (r, z) in (0, L) x (-L, L)


@dataclass(frozen=True)
class UniformRZ:
    n: int

    def __call__(self, scene, key):
        k1, k2 = jax.random.split(key)
        m = self.n // 3
        r = np.asarray(jax.random.uniform(k1, (m,), minval=0.02 * L, maxval=0.98 * L))
        z = np.asarray(jax.random.uniform(k2, (m,), minval=-0.98 * L, maxval=0.98 * L))
        pos = np.tile(np.stack([r, z], 1), (3, 1))
        species = np.repeat(np.arange(3), m)
        dens = np.array([1e18, 1e18, 1e16])[species]
        # counts = n * ring volume of the particle's share of the (r, z) plane
        area = 2 * L * L / m
        counts = dens * 2 * np.pi * pos[:, 0] * area
        h = 1.3 * np.sqrt(area)
        return make_state(pos, counts, geometry="axisym", species=species, h=h, key=key)


def bench_scene(n: int, method: str, coupling: str = "conservative", spare: float = 0.0) -> Scene:
    e = ParticleSpecies("e", -1, units.m_e, Transport(mobility="morrow_lowke", diffusion="morrow_lowke"))
    p = ParticleSpecies("M+", 1, 28.85 * units.AMU, Transport(mobility="morrow_lowke"))
    m = ParticleSpecies("M-", -1, 32.0 * units.AMU, Transport(mobility="morrow_lowke"))
    return Scene(
        name=f"bench-{method}-{n}", geometry="axisym", domain=((0.0, L), (-L, L)),
        species=(e, p, m), initial=UniformRZ(n),
        external=ExternalField.point_charge(-1e-7, (0.0, 0.0), softening=1e-3),
        chemistry="air_morrow_lowke",
        solver=Solver(field_method=method, field_kernel="cubic", chemistry_method="exponential",
                      chemistry_substeps=2, dt_max=1e-11, chemistry_coupling=coupling),
        t_end=1e-9,
    )


def measure(n: int, method: str, repeats: int) -> dict:
    sc = bench_scene(n, method)
    st = sc.initial_state()
    params = sc.default_params()
    stepper = stepmod.make_step(sc)
    t0 = time.perf_counter()
    nbrs = stepper.neighbors(st)
    t_alloc = time.perf_counter() - t0
    no_field = sc.replace(space_charge=False, external=ExternalField())

    field_fn = jax.jit(lambda s: stepmod._self_field(sc, s, params))
    sph_fn = jax.jit(lambda s, nb: stepmod.environment(no_field, s, params, nb).densities)
    env = stepper.environment(st, params, nbrs)
    dt = 1e-12
    chem_fn = jax.jit(lambda s, en: stepmod.chemistry_stage(sc, s, en, params, dt)[0].counts)
    step_fn = lambda s, nb: stepper.step(s, params, nb)[0].positions  # noqa: E731

    ts = B.timed(step_fn, st, nbrs, repeat=repeats)
    compile_step, t_step = ts.compile_s, ts.median_s
    t_field = B.timed(field_fn, st, repeat=repeats).median_s
    t_sph = B.timed(sph_fn, st, nbrs, repeat=repeats).median_s
    t_chem = B.timed(chem_fn, st, env, repeat=repeats).median_s
    field_share = 3 * t_field / t_step
    sph_share = 3 * t_sph / t_step
    chem_share = t_chem / t_step
    return {
        "n": int(st.positions.shape[0]), "method": method, "step_s": t_step,
        "compile_step_s": compile_step, "statistic": B.STATISTIC, "repeats": ts.repeats,
        "neighbor_allocate_s": t_alloc,
        "field_eval_s": t_field, "sph_env_eval_s": t_sph, "chemistry_s": t_chem,
        "share": {"field": field_share, "sph": sph_share, "chemistry": chem_share,
                  "update_and_rest": max(0.0, 1.0 - field_share - sph_share - chem_share)},
        "n_pairs": int(nbrs.n_pairs) if nbrs is not None else 0,
    }


def measure_coupling(n: int, method: str, repeats: int) -> dict:
    """Chemistry coupling cost at N (see the module docstring): seconds per call."""
    from jaxspark import chemistry
    from jaxspark import transport as tr

    out = {"n": None, "method": method, "statistic": B.STATISTIC}
    dt = 1e-12
    for coupling in ("conservative", "kernel_local"):
        sc = bench_scene(n, method, coupling)
        st = sc.initial_state()
        params = sc.default_params()
        stepper = stepmod.make_step(sc)
        nbrs = stepper.neighbors(st)
        env = stepper.environment(st, params, nbrs)
        out["n"] = int(st.positions.shape[0])
        if coupling == "conservative":
            mech = tr.scene_mechanism(sc)
            N_gas = jax.numpy.full((out["n"],), sc.gas.number_density)

            def integ(s, en):
                return chemistry.integrate(mech, en.densities, en.E_abs, N_gas, s.gas_temperature,
                                           dt, params.get("chemistry"), method=sc.solver.chemistry_method,
                                           substeps=sc.solver.chemistry_substeps,
                                           return_amounts=True)[1]

            out["integrate_s"] = B.timed(jax.jit(integ), st, env, repeat=repeats).median_s
        chem = jax.jit(lambda s, en, sc=sc: stepmod.chemistry_stage(sc, s, en, params, dt)[0].counts)
        out[f"stage_{coupling}_s"] = B.timed(chem, st, env, repeat=repeats).median_s
        step_fn = lambda s, nb, stp=stepper: stp.step(s, params, nb)[0].counts  # noqa: E731
        out[f"step_{coupling}_s"] = B.timed(step_fn, st, nbrs, repeat=repeats).median_s
        out[f"coupling_{coupling}_s"] = max(out[f"stage_{coupling}_s"] - out["integrate_s"], 0.0)
        out[f"coupling_{coupling}_share_of_step"] = out[f"coupling_{coupling}_s"] / out[f"step_{coupling}_s"]
        out["n_pairs"] = int(nbrs.n_pairs) if nbrs is not None else 0
    return out


def main_coupling(args) -> int:
    data = B.load_json(args.out) if os.path.exists(args.out) else {"benchmark": "step"}
    rows = []
    method = args.methods[0]
    for n in sorted(args.sizes):
        row = measure_coupling(n, method, args.repeat)
        rows.append(row)
        print(json.dumps(row), flush=True)
        data["chemistry_coupling"] = {
            "scene": "bench_step's axisym e/M+/M- scene, air_morrow_lowke (3 species co-located: "
                     "every product has a carrier in the host's support, nothing spawns)",
            "machine": B.machine(), "load_average": os.getloadavg()[0],
            "timing_statistic": B.STATISTIC, "field_method": method, "rows": rows,
            "note": "integrate_s: reactions alone; stage_<c>_s: the chemistry stage with coupling "
                    "c; coupling_<c>_s = stage - integrate (the coupling's own cost, per call: "
                    "one per step); step_<c>_s: one whole step. Wall-clock medians on a shared "
                    "2-core machine (~2x noise); both couplings timed in the same window."}
        B.write_json(args.out, data, indent=1)
    return 0


def main(argv=None) -> int:
    ap = B.parser(__doc__, B.bench_path("step.json"))
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 3000, 10000, 30000, 100000])
    ap.add_argument("--methods", nargs="+", default=["direct", "tree"])
    ap.add_argument("--repeats", type=int, dest="repeat", help="alias of --repeat")
    ap.add_argument("--max-seconds", type=float, default=8.0,
                    help="stop growing N for a method once one step takes longer")
    ap.add_argument("--merge", action="store_true",
                    help="keep the --out json's rows of the methods not run now")
    ap.add_argument("--coupling", action="store_true",
                    help="measure the chemistry coupling cost (key chemistry_coupling) only")
    args = ap.parse_args(argv)
    if args.coupling:
        if args.sizes == ap.get_default("sizes"):
            args.sizes = [1000, 3000, 10000]
        if args.methods == ap.get_default("methods"):
            args.methods = ["direct"]
        return main_coupling(args)
    if args.quick:
        args.sizes = [n for n in args.sizes if n <= 1000] or [1000]
    rows = []
    kept, old_notes = [], {}
    old_all = B.load_json(args.out)
    if args.merge and os.path.exists(args.out):
        old = B.load_json(args.out)
        kept = [r for r in old.get("rows", []) if r["method"] not in args.methods]
        old_notes = {m: old.get("machines", {}).get(m, old.get("machine")) for m in {r["method"] for r in kept}}

    def write():
        fits, last_decade = {}, {}
        all_rows = kept + rows
        for method in sorted({x["method"] for x in all_rows}):
            r = sorted((x for x in all_rows if x["method"] == method), key=lambda x: x["n"])
            if len(r) >= 2:
                ns = np.array([x["n"] for x in r], float)
                ts = np.array([x["step_s"] for x in r], float)
                fits[method] = float(np.polyfit(np.log(ns), np.log(ts), 1)[0])
                last_decade[method] = {"from_n": int(ns[-2]), "to_n": int(ns[-1]),
                                       "exponent": float(np.log(ts[-1] / ts[-2]) / np.log(ns[-1] / ns[-2]))}
        machines = {m: old_notes.get(m) for m in old_notes}
        machines.update({m: B.machine() for m in args.methods})
        out = {"benchmark": "step", "scene": "axisym e/M+/M-, Morrow-Lowke chemistry, "
               "cubic-kernel ring field, point charge", "machine": B.machine(),
               "timing_statistic": B.STATISTIC, "machines": machines,
               "rows": all_rows, "scaling_exponent": fits, "scaling_exponent_last_interval": last_decade,
               "note": "step_s: median wall time of one jitted step (3 environment evaluations, "
                       "1 chemistry solve, 2 transport stages); shares are component time x "
                       "calls per step / step time; shared 2-core machine, ~2x noise"}
        if "chemistry_coupling" in old_all:  # written by --coupling: kept as it is
            out["chemistry_coupling"] = old_all["chemistry_coupling"]
        B.write_json(args.out, out, indent=1)
        return fits

    fits = {}
    for method in args.methods:
        for n in sorted(args.sizes):
            row = measure(n, method, args.repeat)
            rows.append(row)
            print(json.dumps(row), flush=True)
            fits = write()  # after every size: a killed run keeps what it measured
            if row["step_s"] > args.max_seconds:
                print(f"{method}: step took {row['step_s']:.2f} s at N = {n}; stopping", flush=True)
                break
    print("scaling exponents (t ~ N^p):", fits)
    return 0


if __name__ == "__main__":
    sys.exit(main())
