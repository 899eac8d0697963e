"""Benchmark the neighbour-list backends and the SPH pair sums that use them.

For each case (geometry, N) and backend ("jax_md" cell list, "kdtree" scipy cKDTree via
pure_callback) it measures, float64 on this machine's default JAX device:
  allocate_s        host allocation (first call, compile included; allocate_median_s: later calls)
  rebuild_s         one jit-compiled update that rebuilds (median of repeats, compile excluded)
  skip_s            one jit-compiled update that skips the rebuild (skin check only)
  compile_update_s  first call of the jitted update (compile)
and, once per case, density_s: the SPH density sum on that list (cubic kernel; axisym uses the
ring-averaged kernel). Section "streamer": the ``streamer-benchmark`` scene (default resolution,
h doubling band by band) stepped with a scalar-cutoff list (support x max h, the step's list
before per-particle radii) and with the step's per-particle list (pairs |x_k - x_j| <
max(R_k, R_j), R = support x h), the two timed alternately step by step in one process
(compilation excluded): pairs, pairs per particle of the finest band, per-step wall time, and
the largest relative difference of the two runs' states. Writes docs/benchmarks/neighbors.json
(sections not run are kept). Timings on a shared 2-core machine are noisy (the load average
is recorded).

    python scripts/bench_neighbors.py [--sizes 1000 10000] [--repeats 5] [--sections backends,streamer]
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import time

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


def _scalar_list(scene, state):
    """The step's list before per-particle radii: one cutoff support x max(h) (x h_max_factor
    with adaptive h), skin neighbor_skin x cutoff."""
    from jaxspark.step import _neighbor_cutoff, neighbor_backend

    cutoff = _neighbor_cutoff(scene, state.h)
    span = max(hi - lo for lo, hi in scene.domain)
    return neighbors.allocate(
        state.positions, cutoff, geometry=scene.geometry,
        capacity_multiplier=scene.solver.neighbor_capacity,
        skin=scene.solver.neighbor_skin * cutoff, mask=state.alive,
        backend=neighbor_backend(scene), box_margin=span + cutoff)


def _finest_band_pairs(nbrs, state):
    """Pairs per particle over the particles of the smallest h (row 0 = the particle)."""
    h = np.asarray(state.h)
    alive = np.asarray(state.alive, bool)
    fine = alive & (h <= h[alive].min() * (1 + 1e-6))
    k = np.asarray(nbrs.idx[0])
    k = k[k < h.size]
    return float(np.sum(fine[k]) / max(int(fine.sum()), 1)), int(fine.sum())


def bench_streamer(steps: int) -> dict:
    import jaxspark
    from jaxspark.step import make_step

    scene = jaxspark.scenes.get("streamer-benchmark")
    stepper = make_step(scene)
    st0 = scene.initial_state()
    params = scene.default_params()
    lists = {"global_cutoff": _scalar_list(scene, st0), "per_particle": stepper.neighbors(st0)}
    rec = {"scene": "streamer-benchmark (defaults)", "n_particles": int(st0.positions.shape[0]),
           "h_values_m": sorted({float(f"{v:.6g}") for v in np.asarray(st0.h)}), "steps": steps}
    states, times = {}, {k: [] for k in lists}
    for name, nb in lists.items():
        per_fine, n_fine = _finest_band_pairs(nb, st0)
        rec[name] = {"pairs": int(nb.n_pairs), "capacity": int(nb.capacity),
                     "pairs_per_particle": int(nb.n_pairs) / int(np.sum(np.asarray(st0.alive))),
                     "pairs_per_finest_particle": per_fine}
        rec["n_finest"] = n_fine
        t0 = time.perf_counter()
        out = jax.block_until_ready(stepper.step(st0, params, nb))
        rec[name]["first_step_s"] = time.perf_counter() - t0
        states[name] = out
        print(name, rec[name], flush=True)
    for _ in range(steps):  # alternate the two lists step by step (same load for both)
        for name in lists:
            st, nb, _info = states[name]
            t0 = time.perf_counter()
            states[name] = jax.block_until_ready(stepper.step(st, params, nb))
            times[name].append(time.perf_counter() - t0)
    for name in lists:
        st, nb, _info = states[name]
        assert not bool(neighbors.overflowed(nb)), name
        rec[name].update(step_median_s=statistics.median(times[name]), step_times_s=times[name],
                         step_statistic=B.STATISTIC)
    a, b = states["global_cutoff"][0], states["per_particle"][0]
    rec["max_rel_diff"] = {f: float(np.max(np.abs(np.asarray(getattr(a, f)) - np.asarray(getattr(b, f))))
                                    / max(float(np.max(np.abs(np.asarray(getattr(a, f))))), 1e-300))
                           for f in ("positions", "counts")}
    rec["speedup_step"] = rec["global_cutoff"]["step_median_s"] / rec["per_particle"]["step_median_s"]
    rec["pair_ratio"] = rec["global_cutoff"]["pairs"] / rec["per_particle"]["pairs"]
    print(json.dumps({k: v for k, v in rec.items() if k not in lists}), flush=True)
    return rec


def main():
    ap = B.parser(__doc__, B.bench_path("neighbors.json"), repeat=5, sections="backends,streamer")
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000])
    ap.add_argument("--geometries", nargs="+", default=["3d", "axisym"])
    ap.add_argument("--repeats", type=int, dest="repeat", help="alias of --repeat")
    ap.add_argument("--streamer-steps", type=int, default=4,
                    help="timed steps per list in the streamer section (after the first)")
    args = ap.parse_args()
    sections = set(args.sections.split(","))
    if args.quick:
        args.sizes = [n for n in args.sizes if n <= 1000] or [1000]
    old = B.load_json(args.out)
    out = dict(
        benchmark="neighbour lists (jax_md cell list vs scipy cKDTree) and the SPH density sum; "
                  "scalar-cutoff vs per-particle lists in the streamer-benchmark step",
        machine=B.machine(), timing_statistic=B.STATISTIC, repeats=args.repeat,
        setup="uniform random particles, mean spacing 1, h = 1.2, cutoff 2h, skin 0.2 cutoff, float64",
        rows=old.get("rows", []),
    )
    if "streamer_benchmark" in old:
        out["streamer_benchmark"] = old["streamer_benchmark"]
    if "backends" not in sections and "machine" in old:  # the rows keep their own record
        out["machine"] = old["machine"]
    if "backends" in sections:
        out["rows"] = rows = []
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
    if "streamer" in sections:
        out["streamer_benchmark"] = dict(bench_streamer(max(int(args.streamer_steps), 1)),
                                         machine=B.machine())
    B.write_json(args.out, out)
    print("wrote", args.out)


if __name__ == "__main__":
    main()
