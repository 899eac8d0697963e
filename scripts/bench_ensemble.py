"""Ensemble throughput: jaxspark.ensemble (vmap + jit over members) against the same members
run one after another (one compiled single-member rollout, called M times).

Scene: leader tip, n = 46 net-charge particles, random placement per PRNG key, fixed dt = 1 ns,
``--steps`` steps (default 200). M = 1, 4, 16, 64, 256 (``--members``). Reported per M: the
ensemble's run time (compiled, best of 3), two sequential baselines -- the one compiled
single-member rollout called M times (the hardware floor) and ``jaxspark.simulate`` called M
times (what a user's loop does: host loop per chunk, compiled once) -- the speedups (goal >= 8
at M = 64), compile times and member-steps per second; each time as wall clock and as this
process's CPU time (``time.process_time``, all threads: less sensitive to other users of a
shared machine). ``profile``: CPU time of one self-field evaluation against one whole step
(the per-member work that vmap cannot amortise). Writes docs/benchmarks/ensemble.json and
docs/figures/ensemble_throughput.png.
"""

from __future__ import annotations

import json
import os
import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _bench as B  # noqa: E402

ROOT = B.ROOT
OUT_JSON = B.bench_path("ensemble.json")
FIG = os.path.join(B.FIG_DIR, "ensemble_throughput.png")


def profile_step(sc, state, params, reps: int = 20) -> dict:
    """CPU time of 50 self-field evaluations and of 50 whole steps (each in a lax.scan)."""
    from jaxspark.step import _self_field, make_step

    step_fn = make_step(sc).step_fn

    def fields(s):
        def body(c, _):
            E = _self_field(sc, c, params)
            return c._replace(positions=c.positions + 1e-15 * E), None
        return jax.lax.scan(body, s, None, length=50)[0]

    def steps(s):
        def body(c, _):
            return step_fn(c, params, None, 1.0)[0], None
        return jax.lax.scan(body, s, None, length=50)[0]

    out = {}
    for name, f in (("field", fields), ("step", steps)):
        out[f"{name}_cpu_ms"] = 1e3 * B.timed(jax.jit(f), state, repeat=reps).cpu_median_s / 50
    out["field_share_of_step"] = out["field_cpu_ms"] / out["step_cpu_ms"]
    out["pairs"] = int(state.positions.shape[0]) ** 2
    out["field_cpu_ns_per_pair"] = 1e6 * out["field_cpu_ms"] / out["pairs"]
    return out


def main(argv=None) -> int:
    from jaxspark import scenes
    from jaxspark.ensemble import _stack_states, member_keys
    from jaxspark.run import rollout, simulate

    ap = B.parser(__doc__, OUT_JSON)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--members", type=int, nargs="*", default=[1, 4, 16, 64, 256])
    ap.add_argument("--dt", type=float, default=1e-9)
    args = ap.parse_args(argv)

    base = scenes.get("leader-tip")
    sc = base.replace(solver=base.solver.__class__(**{**base.solver.__dict__, "dt_fixed": args.dt}),
                      observe_every=10, chunk_steps=100)
    T = int(args.steps)
    t_end = T * args.dt
    params = sc.default_params()
    kmax = member_keys(max(args.members), seed=7)
    t0 = time.perf_counter()
    states = [sc.initial_state(kmax[i]) for i in range(max(args.members))]
    t_states = time.perf_counter() - t0

    prof = profile_step(sc, states[0], params)
    print(json.dumps({"profile": prof}), flush=True)
    single = jax.jit(lambda st: rollout(sc, st, params, T, t_stop=t_end))
    ts = B.timed(single, states[0], repeat=args.repeat)
    single_compile, t_single, c_single = ts.first_call_s, ts.median_s, ts.cpu_median_s
    simulate(sc, params, t_end=t_end, state=states[0])  # compile once
    rows = []
    for M in args.members:
        batch = _stack_states(states[:M])
        pb = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (M,) + jnp.shape(a)), params)
        fn = jax.jit(jax.vmap(lambda st, p: rollout(sc, st, p, T, t_stop=t_end)))
        te = B.timed(fn, batch, pb, repeat=args.repeat)
        out, comp, t_ens, c_ens = te.result, te.first_call_s, te.median_s, te.cpu_median_s
        # sequential: every member through the one compiled single-member function
        tq = B.timed(lambda: [single(states[i]) for i in range(M)], warm=False, repeat=args.repeat)
        t_seq, c_seq = tq.median_s, tq.cpu_median_s
        # sequential jaxspark.simulate (same scene: compiled once above)
        tm = B.timed(lambda: [simulate(sc, params, t_end=t_end, state=states[i]).state
                              for i in range(M)], warm=False, repeat=args.repeat)
        t_sim, c_sim = tm.median_s, tm.cpu_median_s
        # same numbers: member 0 of the batch vs its own single run
        s0, o0 = single(states[0])
        same = float(np.max(np.abs(np.asarray(out[1]["power"][0]) - np.asarray(o0["power"]))))
        row = {"members": M, "ensemble_s": t_ens, "ensemble_cpu_s": c_ens,
               "ensemble_compile_s": comp,
               "sequential_s": t_seq, "sequential_cpu_s": c_seq,
               "sequential_simulate_s": t_sim, "sequential_simulate_cpu_s": c_sim,
               "speedup": t_seq / t_ens, "speedup_cpu": c_seq / c_ens,
               "speedup_vs_simulate": t_sim / t_ens, "speedup_vs_simulate_cpu": c_sim / c_ens,
               "member_steps_per_s": M * T / t_ens,
               "cpu_ms_per_member_step": 1e3 * c_ens / (M * T),
               "max_abs_diff_member0_W": same, "load_average": list(os.getloadavg())}
        rows.append(row)
        print(json.dumps(row), flush=True)
    out = {"description": "ensemble throughput (scripts/bench_ensemble.py)",
           "machine": B.machine(), "timing_statistic": B.STATISTIC,
           "repeats": args.repeat, "scene": "leader-tip n=46 (net), fixed dt",
           "dt_s": args.dt, "steps": T, "initial_states_s": t_states,
           "single_compile_s": single_compile, "single_run_s": t_single,
           "single_run_cpu_s": c_single,
           "single_cpu_ms_per_step": 1e3 * c_single / T, "profile": prof, "rows": rows,
           "goal": "speedup >= 8 at 64 members",
           "note": ("speedup: wall clock; speedup_cpu: process CPU time (robust to other users of "
                    "a shared machine). The per-member work is dominated by the O(n^2) ring "
                    "field (profile.field_share_of_step), which vmap batches but cannot remove, "
                    "so on a CPU the ceiling is ~1/(1 - field share) x the cores XLA uses.")}
    B.write_json(args.out, out, indent=1)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4))
    Ms = [r["members"] for r in rows]
    ax.loglog(Ms, [r["speedup"] for r in rows], "o-", label="vs compiled rollout x M (wall)")
    ax.loglog(Ms, [r["speedup_cpu"] for r in rows], "s--", label="vs compiled rollout x M (CPU)")
    ax.loglog(Ms, [r["speedup_vs_simulate"] for r in rows], "^-", label="vs simulate() x M (wall)")
    ax.axhline(8, color="k", lw=0.5, label="goal 8x")
    ax.set_xlabel("members M")
    ax.set_ylabel("speedup")
    ax.set_title(f"leader tip n = 46, {T} steps, {jax.default_backend()}")
    ax.legend()
    fig.tight_layout()
    os.makedirs(os.path.dirname(FIG), exist_ok=True)
    fig.savefig(FIG, dpi=120)
    return 0


if __name__ == "__main__":
    sys.exit(main())
