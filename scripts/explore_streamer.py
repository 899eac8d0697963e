"""Explore the streamer-benchmark case 1 run for a bounded wall time: one row per observation
(t, step, max|E|, z(max|E|), max n_e, dt, limiter, electrode currents, wall s).

    python scripts/explore_streamer.py "dict(dt_max=5e-11)" 1800 docs/benchmarks/streamer_case1_explore.json

argv: scene overrides (a Python dict literal), wall-time limit [s], output JSON. Wall times are
those of the machine it ran on (the 2-core machine shared with other jobs for the stored file).
"""
import time, sys, json, jax, numpy as np
jax.config.update("jax_enable_x64", True)
import jaxspark
from jaxspark.scene import LIMITERS
kw = eval(sys.argv[1]) if len(sys.argv) > 1 else {}
wall_limit = float(sys.argv[2]) if len(sys.argv) > 2 else 600
sc = jaxspark.scenes.get("streamer-benchmark", case=1, **kw)
st = sc.initial_state()
print("particles", st.positions.shape[0], kw, flush=True)
t0 = time.time(); rows = []
try:
  for ch in jaxspark.run.iterate(sc, t_end=sc.t_end):
    o = ch.observables
    for i in range(len(o["time"])):
        rows.append(dict(t=float(o["time"][i]), step=int(o["step"][i]), Emax=float(o["max_field"][i]),
                         zmax=float(o["max_field_z"][i]), ne=float(o["max_electron_density"][i]),
                         dt=float(o["dt"][i]), lim=LIMITERS[int(o["limiter"][i])],
                         I=[float(x) for x in o["electrode_current"][i]], wall=time.time()-t0))
    r = rows[-1]
    print(f"t={r['t']*1e9:.3f} ns step={r['step']} Emax={r['Emax']/1e6:.3f} MV/m z={r['zmax']*1e3:.3f} mm ne={r['ne']:.3g} dt={r['dt']:.3g} {r['lim']} I={r['I']} wall={r['wall']:.0f}s", flush=True)
    if time.time() - t0 > wall_limit: break
except Exception as e:
    print("FAILED", repr(e), flush=True)
json.dump(rows, open(sys.argv[3] if len(sys.argv) > 3 else "/tmp/el/case1.json", "w"))
