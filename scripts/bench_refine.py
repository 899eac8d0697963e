"""Cost of a refinement pass against a step -> docs/benchmarks/refine_speed.json.

    python scripts/bench_refine.py [--n 100000] [--repeat 5]

Scene: gaussian-drift (2d, drift + diffusion through SPH, neighbour list, adaptive h) with
about n particles and 50 % spare slots; a Region asks for h / 2 over the central tenth of the
particles (split), h_max = 3 h0 elsewhere (merge candidates everywhere else). Timed, jitted,
interleaved (repeated, best of): 1. one step of the scene without refinement (fresh list: no
rebuild); 2. jaxspark.refine.refine_pass alone (criteria, merge pairing, merge, split; a Region
criterion: no density-gradient pass) on that state; 3. one step with Refinement(every=1) (the
pass at the step's end; it marks the list, which the next step rebuilds); 4. "rebuild": the
list rebuild alone that a pass forces on the next step (the neighbour update with every
reference moved). The pass runs every ``Refinement.every`` steps: its amortised cost is
(pass + rebuild) / every, against a step.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--skip-refined-step", action="store_true", default=True,
                    help="leave out the plain step on the refined state (its h not yet adapted: "
                         "many pairs, slow)")
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "benchmarks", "refine_speed.json"))
    args = ap.parse_args(argv)
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    import jaxspark
    from jaxspark import capacity, refine
    from jaxspark.step import make_step

    m = int(round(args.n ** 0.5))
    base = jaxspark.scenes.get("gaussian-drift", n_per_axis=m)
    s0 = base.initial_state()
    h0 = float(s0.h[0])
    half = 0.5 * (base.domain[0][1] - base.domain[0][0]) * 0.3
    ref = refine.Refinement(criteria=(refine.Region((-half, -half), (half, half), 0.5 * h0),),
                            h_min=0.1 * h0, h_max=3 * h0, every=1)
    plain = dataclasses.replace(base, solver=dataclasses.replace(base.solver, adapt_h=True))
    hooked = dataclasses.replace(plain, solver=dataclasses.replace(plain.solver, refinement=ref))
    state = capacity.grow(s0, 1.5)
    params = plain.default_params()
    sp, sh = make_step(plain), make_step(hooked)
    nb = sh.neighbors(state)
    env = sp.environment(state, params, nb)
    n = state.positions.shape[0]
    dens = env.densities[jnp.arange(n), state.species]
    kinetic = tuple(s.transport.motion == "momentum" for s in plain.species)

    @jax.jit
    def one_pass(st, env, idx):
        loc = refine.Local(st.positions, env.E_abs, dens, None,
                           jnp.full((n,), plain.gas.number_density))
        return refine.refine_pass(ref, st, loc, idx, geometry=plain.geometry, domain=plain.domain,
                                  masses=plain.masses, kinetic=kinetic,
                                  distance=env.pairs.r)   # as the step does

    from jaxspark.step import _neighbor_radius, _update_neighbors

    @jax.jit
    def rebuild(st, nb):
        far = jnp.where(st.alive[:, None], st.positions + nb.particle_skin[:, None],
                        nb.reference_positions)
        return _update_neighbors(dataclasses.replace(nb, reference_positions=far),
                                 st.positions, st.alive, _neighbor_radius(plain, st.h))

    fns = {"step": lambda: sp.step(state, params, nb), "rebuild": lambda: rebuild(state, nb),
           "pass": lambda: one_pass(state, env, nb.idx),
           "step_with_pass": lambda: sh.step(state, params, nb)}
    if not args.skip_refined_step:
        refined, _ = one_pass(state, env, nb.idx)
        nb_ref = sp.neighbors(refined)
        fns["step_on_refined"] = lambda: sp.step(refined, params, nb_ref)
    for f in fns.values():
        jax.block_until_ready(f())
    times = {k: [] for k in fns}
    for _ in range(args.repeat):
        for k, f in fns.items():
            t = time.perf_counter()
            jax.block_until_ready(f())
            times[k].append(time.perf_counter() - t)
    best = {k: float(min(v)) for k, v in times.items()}
    new, info = one_pass(state, env, nb.idx)
    out = {"n_slots": n, "n_alive": int(state.alive.sum()), "backend": jax.default_backend(),
           "device": str(jax.devices()[0]), "repeat": args.repeat, "seconds_best": best,
           "seconds_all": times, "n_split": int(info.n_split), "n_merged": int(info.n_merged),
           "pass_over_step": best["pass"] / best["step"],
           "rebuild_over_step": best["rebuild"] / best["step"],
           "pass_and_rebuild_over_step": (best["pass"] + best["rebuild"]) / best["step"],
           "hooked_over_step_minus_1": best["step_with_pass"] / best["step"] - 1.0,
           "hooked_over_step_on_refined_minus_1":
               best["step_with_pass"] / best["step_on_refined"] - 1.0
               if "step_on_refined" in best else None,
           "note": "CPU timings on a shared 2-core machine (other jobs running); interleaved, "
                   "best of repeat. The pass runs at the end of every Refinement.every-th step "
                   "and forces the next step's list rebuild: its amortised share of a step is "
                   "pass_and_rebuild_over_step / every."}
    print(json.dumps({k: v for k, v in out.items() if k != "seconds_all"}, indent=1))
    with open(args.out, "w") as f:
        json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
