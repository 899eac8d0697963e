"""Cost of one streamer-benchmark step and of its parts (pair geometry, mesh field,
environment) for the neighbour-list and ring-quadrature choices (``pair_list`` "all" /
"mobile", ``ring_nodes`` 6 / 3), at one lattice, interleaved so that a busy machine loads every
variant alike.

    python scripts/bench_streamer_step.py                    # -> docs/benchmarks/streamer_step.json
    python scripts/bench_streamer_step.py --lattice '{"spacing": 5e-5, "mesh": 500, "mesh_h_max": 6.5e-5}'

Per variant: the particles, the valid pairs and the list capacity, and the median seconds of
``pair_geometry`` (jaxspark.step.pair_geometry: the SPH kernel terms of every listed pair),
``self_field`` (jaxspark.bounded.self_field: deposit, solve, interpolate), ``environment``
(both plus the SPH densities) and the whole compiled ``step`` (neighbour update, three
environments' worth of sums, chemistry, transport), each after its compiling call, with the
CPU seconds of the timed calls (robust where other jobs share the machine).
"""

from __future__ import annotations

import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import _bench as B  # noqa: E402

LATTICE = {"spacing": 7e-5, "fine_radius": 6e-4, "levels": 4, "mesh": 144}
VARIANTS = [("all", 6), ("mobile", 6), ("mobile", 3)]


def main(argv=None) -> dict:
    ap = B.parser(__doc__, B.bench_path("streamer_step.json"))
    ap.add_argument("--lattice", default=json.dumps(LATTICE), help="scene overrides (JSON)")
    ap.add_argument("--rounds", type=int, default=2, help="interleaved rounds (median over all)")
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    import jaxspark
    from jaxspark import bounded
    from jaxspark import step as stp

    lattice = json.loads(args.lattice)
    if args.quick:
        lattice = {"spacing": 2e-4, "mesh": 64}
    built = {}
    for pl, rn in VARIANTS:
        sc = jaxspark.scenes.get("streamer-benchmark", case=1, pair_list=pl, ring_nodes=rn, **lattice)
        st = sc.initial_state()
        S = stp.make_step(sc)
        nb = S.neighbors(st)
        p = sc.default_params()
        fns = {
            "pair_geometry": jax.jit(lambda s, nb, sc=sc: stp.pair_geometry(sc, s, nb)),
            "self_field": jax.jit(lambda s, nb, sc=sc: bounded.self_field(sc, s)),
            "environment": jax.jit(lambda s, nb, sc=sc, p=p: stp.environment(sc, s, p, nb)),
            "step": lambda s, nb, S=S, p=p: S.step(s, p, nb)[0].counts,
        }
        built[(pl, rn)] = (st, nb, fns)
    times = {k: {name: [] for name in built[k][2]} for k in built}
    cpu = {k: {name: [] for name in built[k][2]} for k in built}
    compile_s = {k: {} for k in built}
    for rnd in range(max(1, args.rounds)):
        for k, (st, nb, fns) in built.items():
            for name, fn in fns.items():
                t = B.timed(fn, st, nb, repeat=args.repeat, warm=(rnd == 0))
                times[k][name] += t.times_s
                cpu[k][name].append(t.cpu_median_s)
                if rnd == 0:
                    compile_s[k][name] = t.compile_s
    import statistics

    rows = []
    for (pl, rn), (st, nb, _) in built.items():
        row = {"pair_list": pl, "ring_nodes": rn, "particles": int(st.positions.shape[0]),
               "pairs": int(nb.n_pairs), "capacity": int(nb.capacity)}
        for name in times[(pl, rn)]:
            row[name + "_s"] = statistics.median(times[(pl, rn)][name])
            row[name + "_cpu_s"] = statistics.median(cpu[(pl, rn)][name])
            row[name + "_compile_s"] = compile_s[(pl, rn)][name]
        rows.append(row)
        print(f"{pl:6s} ring {rn}: pairs {row['pairs']} cap {row['capacity']}  " + "  ".join(
            f"{n} {row[n + '_s']:.3f} s" for n in times[(pl, rn)]), flush=True)
    base = rows[0]["step_s"]
    for row in rows:
        row["step_speedup_vs_all_6"] = base / row["step_s"]
    out = {"description": __doc__.strip().splitlines()[0], "lattice": lattice, "rows": rows,
           "machine": B.machine()}
    B.write_json(args.out, out)
    return out


if __name__ == "__main__":
    main()
