"""Initial max|E| of the streamer benchmark (``streamer-benchmark``, case 1, t = 0) against
particle spacing, field mesh and the mesh deposit's h cap: how the particle and mesh
representation of the Gaussian seed converge on the exact field.

    python scripts/streamer_initial_field.py            # -> docs/benchmarks/streamer_initial_field.json

Reference: the Gaussian ion seed (5e18 m^-3, w = 0.4 mm at z0 = 1 cm) on the axis in closed
form (enclosed charge q [erf(a) - 2 a exp(-a^2) / sqrt(pi)], a = |z - z0| / w) with its images in
the two planes, plus the electrodes' -V/L (the Neumann wall at r = L is 31 w away): 8.28 MV/m at
z = 9.61 mm. Per row: spacing (finest band) [m], fine_radius [m], levels, mesh, the cap
(``mesh_h_max``: "2 d" the default, twice the mesh spacing; "h" the finest particles' h =
1.3 x spacing), max|E| [V/m], its z [m], the relative error.
"""

from __future__ import annotations

import math
import os
import sys

import numpy as np
from scipy.special import erf

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import _bench as B  # noqa: E402

LENGTH = 1.25e-2
EPS0 = 8.8541878128e-12
E_CHARGE = 1.602176634e-19


def reference_axis_field(V=18.75e3, z0=1e-2, w=0.4e-3, n0=5e18, n_img=20):
    """(max |E_z| V/m, its z m) on the axis (see the module docstring)."""
    z = np.linspace(5e-3, LENGTH, 300001)
    q = E_CHARGE * n0 * math.pi**1.5 * w**3

    def ez(zc, sign):
        d = z - zc
        a = np.abs(d) / w
        enc = q * (erf(a) - 2.0 / math.sqrt(math.pi) * a * np.exp(-a * a))
        return sign * enc / (4 * math.pi * EPS0 * np.maximum(d * d, 1e-30)) * np.sign(d)

    Ez = -V / LENGTH + sum(ez(2 * m * LENGTH + z0, 1.0) + ez(2 * m * LENGTH - z0, -1.0)
                           for m in range(-n_img, n_img + 1))
    k = int(np.argmax(np.abs(Ez)))
    return float(abs(Ez[k])), float(z[k])


# (spacing, fine_radius, levels, meshes): mesh ~ L / spacing and twice, four times that
GRID = [(2e-4, 1.2e-3, 3, (64, 128, 256)), (1e-4, 1.2e-3, 3, (128, 256, 512)),
        (7e-5, 6e-4, 4, (144, 288, 576)), (5e-5, 6e-4, 4, (200, 400, 800)),
        (3.5e-5, 6e-4, 4, (280, 560))]


def main(argv=None) -> dict:
    ap = B.parser(__doc__, B.bench_path("streamer_initial_field.json"))
    args = ap.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    import jaxspark
    from jaxspark.scenes.streamer_benchmark import max_field_on_mesh

    E_ref, z_ref = reference_axis_field()
    rows = []
    for s, fr, lev, meshes in GRID:
        for m in meshes:
            for cap in ("2 d", "h"):
                kw = dict(spacing=s, fine_radius=fr, levels=lev, mesh=m)
                if cap == "h":
                    kw["mesh_h_max"] = 1.3 * s
                sc = jaxspark.scenes.get("streamer-benchmark", case=1, **kw)
                st = sc.initial_state()
                v, z = jax.jit(lambda st, sc=sc: max_field_on_mesh(sc, st))(st)
                row = dict(spacing_m=s, fine_radius_m=fr, levels=lev, mesh=m, cap=cap,
                           particles=int(st.positions.shape[0]), max_field_V_m=float(v),
                           max_field_z_m=float(z), relative_error=float(v) / E_ref - 1.0)
                rows.append(row)
                print(f"spacing {s * 1e3:.3f} mm mesh {m:4d} cap {cap:3s}: max|E| {float(v) / 1e6:.4f} "
                      f"MV/m ({row['relative_error'] * 100:+.2f} %), z {float(z) * 1e3:.3f} mm", flush=True)
    out = {"description": __doc__.strip().splitlines()[0], "reference_V_m": E_ref,
           "reference_z_m": z_ref, "rows": rows, "machine": B.machine()}
    B.write_json(args.out, out)
    return out


if __name__ == "__main__":
    main()
