"""Benchmark the neighbour-list backends and the SPH pair sums that use them.

For each case (geometry, N) and backend ("jax_md" cell list, "kdtree" scipy cKDTree via
pure_callback) it measures, float64 on this machine's default JAX device:
  allocate_s        host allocation (first call, compile included; allocate_median_s: later calls)
  rebuild_s         one jit-compiled update that rebuilds (median of repeats, compile excluded)
  skip_s            one jit-compiled update that skips the rebuild (skin check only)
  compile_update_s  first call of the jitted update (compile)
and, once per case, density_s: the SPH density sum on that list (cubic kernel; axisym uses the
ring-averaged kernel). Writes docs/benchmarks/neighbors.json. Timings on a shared 2-core machine
are noisy (the load average is recorded).

    python scripts/bench_neighbors.py [--sizes 1000 10000] [--repeats 5]
"""

from __future__ import annotations

import json
import os
import sys

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxspark import neighbors, sph  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _bench as B  # noqa: E402


def _cloud(n, geometry, seed=0):
    """Uniform random particles, mean spacing 1 (so h = 1.2 has ~57 neighbours in 3-D)."""
    rng = np.random.default_rng(seed)
    d = 3 if geometry == "3d" else 2
    side = n ** (1 / d)
    x = rng.uniform(0, side, (n, d))
    if geometry == "axisym":
        x[:, 0] = np.abs(x[:, 0])
    return x


def bench_case(geometry, n, backend, repeats):
    x = _cloud(n, geometry)
    h = 1.2
    cutoff = 2 * h
    skin = 0.2 * cutoff
    ta = B.timed(lambda: neighbors.allocate(x, cutoff, geometry=geometry, skin=skin, backend=backend),
                 repeat=repeats)
    nbrs, alloc = ta.result, ta.first_call_s
    update = jax.jit(neighbors.update)
    xj = jnp.asarray(x)
    far = xj + skin  # moved by more than skin/2: rebuild
    near = xj + 0.1 * skin  # within skin/2: skip
    tr = B.timed(lambda: update(far, nbrs).idx, repeat=repeats)
    compile_s, rebuild = tr.first_call_s, tr.median_s
    skip = B.timed(lambda: update(near, nbrs).idx, repeat=repeats).median_s
    assert not bool(neighbors.overflowed(update(far, nbrs)))
    return nbrs, dict(geometry=geometry, n=n, backend=backend, pairs=int(nbrs.n_pairs),
                      capacity=int(nbrs.capacity), allocate_s=alloc, allocate_median_s=ta.median_s, compile_update_s=compile_s,
                      rebuild_s=rebuild, skip_s=skip)


def main():
    ap = B.parser(__doc__, B.bench_path("neighbors.json"), repeat=5)
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000])
    ap.add_argument("--geometries", nargs="+", default=["3d", "axisym"])
    ap.add_argument("--repeats", type=int, dest="repeat", help="alias of --repeat")
    args = ap.parse_args()
    if args.quick:
        args.sizes = [n for n in args.sizes if n <= 1000] or [1000]
    rows = []
    for geometry in args.geometries:
        for n in args.sizes:
            nbrs = None
            for backend in ("kdtree", "jax_md"):
                nbrs, row = bench_case(geometry, n, backend, args.repeat)
                rows.append(row)
                print(json.dumps(row))
            x = jnp.asarray(_cloud(n, geometry))
            dens = jax.jit(lambda p, idx: sph.density(p, 1.2, idx, geometry=geometry))
            rows[-1]["density_s"] = B.timed(dens, x, nbrs.idx, repeat=args.repeat).median_s
            rows[-2]["density_s"] = rows[-1]["density_s"]
            print(f"  density sum {geometry} N={n}: {rows[-1]['density_s']:.4f} s")
    out = dict(
        benchmark="neighbour lists (jax_md cell list vs scipy cKDTree) and the SPH density sum",
        machine=B.machine(), timing_statistic=B.STATISTIC, repeats=args.repeat,
        setup="uniform random particles, mean spacing 1, h = 1.2, cutoff 2h, skin 0.2 cutoff, float64",
        rows=rows,
    )
    B.write_json(args.out, out)
    print("wrote", args.out)


if __name__ == "__main__":
    main()
