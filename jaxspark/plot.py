"""Figures (matplotlib, PNG): the paper's Fig. 3 and Fig. 4, and ``plot_run`` for the CLI.

- :func:`plot_particles` (Fig. 3): the 4 cm x 4 cm window next to the tip, the symmetry axis
  on the left edge (r = 0), each particle a circle whose diameter is proportional to
  log10(|Q_k| / Q_ref) (:func:`marker_sizes`; red positive, blue negative) with a segment
  v_k tau for its velocity (tau chosen so the fastest segment is 10 % of the window).
- :func:`plot_profiles` (Fig. 4): radial profiles about the tip of the positive-ion density,
  the ion temperature and the field strength -- particle values as points, the SPH
  shell-smoothed curve (:mod:`jaxspark.profiles`) as a line.
- :func:`plot_run` (``jaxspark plot F.h5 --out DIR``): reads an H5MD file (or a
  :class:`jaxspark.io.Trajectory`) and writes fig3_particles.png, fig4_profiles.png and, when
  the file has observables, observables.png; a bounded axisymmetric run (electrodes, e.g. the
  streamer benchmark) gets rz_maps.png (:func:`plot_rz_maps`: n_e and |E| in the (r, z)
  plane at several times) and front.png (:func:`plot_front`: max|E|, its z, the length)
  instead of fig4. Returns the paths written.

Object-oriented matplotlib (``matplotlib.figure.Figure``): no pyplot state, no display needed.
Axes are in cm and the densities in cm^-3 (the paper's units); everything computed is SI.
"""

from __future__ import annotations

import os
from typing import Any, Optional, Sequence

import numpy as np

from . import units
from .readback import resolved_scene, run_data

__all__ = [
    "WINDOW_HALF_WIDTH",
    "marker_sizes",
    "tip_window",
    "plot_particles",
    "plot_profiles",
    "plot_observables",
    "plot_rz_maps",
    "plot_front",
    "rz_frames",
    "state_frame",
    "plot_run",
    "run_data",
]

WINDOW_HALF_WIDTH = 0.02  # m: the paper's Fig. 3 shows a 4.0 cm square next to the tip


def _figure(figsize):
    from matplotlib.figure import Figure

    return Figure(figsize=figsize, dpi=120, layout="constrained")


def marker_sizes(charges, *, q_ref: Optional[float] = None, scale: float = 3.0,
                 min_size: float = 1.0):
    """Marker diameters (points) proportional to log10(|Q_k| / Q_ref), Q_ref = min |Q| / 10
    over non-zero charges (so the smallest circle has ``scale`` points); zero charges get
    ``min_size``. Strictly increasing in |Q|. Returns (N,) float (matplotlib ``s`` wants the
    square of this)."""
    q = np.abs(np.asarray(charges, dtype=float))
    if q.ndim != 1:
        raise ValueError(f"charges: expected shape (N,), got {q.shape}")
    if not scale > 0:
        raise ValueError(f"scale: got {scale!r}; expected a number > 0")
    nz = q > 0
    if q_ref is None:
        q_ref = float(q[nz].min()) / 10.0 if np.any(nz) else 1.0
    if not q_ref > 0:
        raise ValueError(f"q_ref: got {q_ref!r}; expected a charge > 0 in C")
    size = np.full(q.shape, float(min_size))
    size[nz] = np.maximum(scale * np.log10(q[nz] / q_ref), min_size)
    return size


def tip_window(z_tip: float = 0.0, half_width: float = WINDOW_HALF_WIDTH):
    """((r_lo, r_hi), (z_lo, z_hi)) in m: the 2 half_width square with the axis as left edge,
    centred on the tip height."""
    return ((0.0, 2.0 * half_width), (z_tip - half_width, z_tip + half_width))


def plot_particles(positions, charges, velocities=None, *, alive=None, window=None,
                   z_tip: float = 0.0, tip_charge: Optional[float] = None, time=None,
                   title: Optional[str] = None, ax=None, segment_fraction: float = 0.1,
                   geometry: str = "axisym"):
    """Fig. 3: particles in the window next to the tip ((r, z) in m, charges C, velocities m/s).

    Returns (fig, ax). Only particles inside ``window`` (default :func:`tip_window`) are
    drawn; marker diameters from :func:`marker_sizes` over the drawn particles.
    """
    pos = np.asarray(positions, dtype=float)
    if pos.ndim != 2 or pos.shape[1] != 2:
        raise ValueError(f"positions: expected (N, 2) (r, z) in m, got shape {pos.shape}")
    q = np.asarray(charges, dtype=float)
    if q.shape != (pos.shape[0],):
        raise ValueError(f"charges: expected shape ({pos.shape[0]},), got {q.shape}")
    alive = np.ones(q.shape, bool) if alive is None else np.asarray(alive, bool)
    win = tip_window(z_tip) if window is None else window
    (r0, r1), (z0, z1) = win
    inside = alive & (pos[:, 0] >= r0) & (pos[:, 0] <= r1) & (pos[:, 1] >= z0) & (pos[:, 1] <= z1)
    if ax is None:
        fig = _figure((5.2, 5.0))
        ax = fig.add_subplot(1, 1, 1)
    else:
        fig = ax.figure
    cm = 1.0 / units.CM
    p = pos[inside]
    qs = q[inside]
    sizes = marker_sizes(qs) if qs.size else np.zeros(0)
    colors = np.where(qs >= 0, "tab:red", "tab:blue")
    if qs.size:
        ax.scatter(p[:, 0] * cm, p[:, 1] * cm, s=sizes**2, facecolors="none", edgecolors=colors,
                   linewidths=0.9, zorder=3)
    seg_note = ""
    if velocities is not None and qs.size:
        v = np.asarray(velocities, dtype=float)[inside]
        vmax = float(np.max(np.sqrt(np.sum(v * v, axis=1))))
        if vmax > 0:
            tau = segment_fraction * (r1 - r0) / vmax
            for (x, z), (vx, vz), c in zip(p, v, colors):
                ax.plot([x * cm, (x + vx * tau) * cm], [z * cm, (z + vz * tau) * cm], color=c,
                        lw=0.8, zorder=2)
            seg_note = f"\nsegment = v x {tau:.2e} s (max |v| = {vmax * cm:.2e} cm/s)"
    axisym = geometry == "axisym"
    if axisym:  # the tip sits on the symmetry axis; other geometries have neither
        ax.plot([0.0], [z_tip * cm], marker="^", color="k", ms=7, zorder=4, clip_on=False)
    if tip_charge is not None and axisym:
        ax.annotate(f"tip Q = {tip_charge:.3g} C", (0.0, z_tip * cm), xytext=(6, -12),
                    textcoords="offset points", fontsize=8)
    ax.set_xlim(r0 * cm, r1 * cm)
    ax.set_ylim(z0 * cm, z1 * cm)
    ax.set_aspect("equal")
    if axisym:
        ax.set_xlabel("r (cm)   [symmetry axis: left edge]")
        ax.set_ylabel("z (cm)")
    else:
        ax.set_xlabel("|x| (cm)" if geometry == "3d" else "x (cm)")
        ax.set_ylabel("z (cm)" if geometry == "3d" else "y (cm)")
    if title is None:
        tt = "" if time is None else f"t = {float(time):.3g} s, "
        title = f"{tt}{int(inside.sum())} of {int(alive.sum())} particles in the window"
    ax.set_title(title, fontsize=9)
    ax.text(0.99, 0.01, "circle diameter ~ log10|Q|; red +, blue -" + seg_note,
            transform=ax.transAxes, fontsize=6, va="bottom", ha="right")
    return fig, ax


def plot_profiles(profiles, *, title: Optional[str] = None,
                  distance_label: str = "distance from the tip (cm)", negative=None,
                  references: Sequence = (), h=None):
    """Fig. 4 from a :class:`jaxspark.profiles.RadialProfiles`: three panels against the distance
    from the tip (cm): charge-carrier density (cm^-3), ion temperature (K), field strength
    (kV/cm). Points: particle values; line: SPH curve. Returns the figure.

    The two estimates differ by construction: a point is one particle's own amount over its own
    SPH volume, m_k N_k; the line is the kernel sum over all particles, sum_j m_j <W>(s; s_j,
    h_j). They agree where neighbouring particles carry similar amounts and part where the
    amounts change between neighbours faster than the kernel resolves (the line is the
    smoothed field, the points scatter about it); the figure says so in a footnote.

    negative: optional (curve (G,), particle values (N,), mask (N,)) in m^-3 of the negative
    carriers (negative species, or the negative part of a net count), drawn in blue beside the
    positive ions. references: (quantity, value, label) triples (a scene's
    ``plot_references``): "distance" [m] -> a vertical line on every panel, "field"
    [V/m] -> a dashed horizontal line on the field panel. h: the particles' smoothing lengths
    [m] (optional): the footnote states their range, the scale the SPH line is smoothed over.
    """
    fig = _figure((11.0, 3.9))
    axes = fig.subplots(1, 3)
    cm = 1.0 / units.CM
    s = np.asarray(profiles.radius) * cm
    sk = np.asarray(profiles.particle_radius) * cm
    ions = np.asarray(profiles.ion_mask, bool)
    panels = [
        ("carrier density (cm$^{-3}$)", np.asarray(profiles.positive_density) * units.CM**3,
         np.asarray(profiles.particle_positive_density) * units.CM**3, ions, True),
        ("ion temperature (K)", np.asarray(profiles.ion_temperature),
         np.asarray(profiles.particle_temperature), ions, False),
        ("field strength (kV/cm)", np.asarray(profiles.field_strength) * 1e-5,
         np.asarray(profiles.particle_field) * 1e-5, np.ones(sk.shape, bool), True),
    ]
    for i, (ax, (label, curve, pts, sel, logy)) in enumerate(zip(axes, panels)):
        ok = sel & np.isfinite(pts) & ((pts > 0) if logy else True)
        name = "positive ions" if i == 0 else ""
        ax.plot(sk[ok], pts[ok], "o", ms=3, color="tab:gray", alpha=0.7,
                label=f"{name} (particles)" if name else "particles")
        good = np.isfinite(curve) & ((curve > 0) if logy else True)
        ax.plot(s[good], curve[good], "-", color="tab:red", lw=1.5,
                label=f"{name} (SPH)" if name else "SPH")
        if i == 0 and negative is not None:
            n_curve, n_pts, n_sel = (np.asarray(x) for x in negative)
            n_curve = n_curve * units.CM**3
            n_pts = n_pts * units.CM**3
            nok = np.asarray(n_sel, bool) & np.isfinite(n_pts) & (n_pts > 0)
            ngood = np.isfinite(n_curve) & (n_curve > 0)
            if np.any(nok) or np.any(ngood):
                ax.plot(sk[nok], n_pts[nok], "s", ms=2.5, color="tab:blue", alpha=0.6,
                        label="negative carriers (particles)")
                ax.plot(s[ngood], n_curve[ngood], "--", color="tab:blue", lw=1.2,
                        label="negative carriers (SPH)")
        if logy and (np.any(good) or np.any(ok)):
            ax.set_yscale("log")
        elif not logy:
            vals = np.concatenate([curve[good], pts[ok]])
            if vals.size and np.ptp(vals) < 1e-3 * max(abs(float(np.mean(vals))), 1e-300):
                mid = float(np.mean(vals))  # (near-)constant: no round-off wiggles on the axis
                ax.set_ylim(mid - 0.05 * abs(mid) - 1e-300, mid + 0.05 * abs(mid) + 1e-300)
            ax.ticklabel_format(axis="y", useOffset=False)
        styles = iter((":", "-.", (0, (1, 3)), (0, (5, 2, 1, 2))) * 4)
        for quantity, value, ref_label in references:
            if quantity == "distance":
                ax.axvline(float(value) * cm, color="k", ls=next(styles), lw=1.0,
                           label=ref_label if i == 0 else None)
            elif quantity == "field" and i == 2:
                ax.axhline(float(value) * 1e-5, color="tab:green", ls="--", lw=1.0,
                           label=ref_label)
        ax.set_xlabel(distance_label)
        ax.set_ylabel(label)
    axes[0].legend(fontsize=6)
    if any(q == "field" for q, _, _ in references):
        axes[2].legend(fontsize=6)
    note = ("points: a particle's own amount over its SPH volume (m_k N_k); lines: the SPH "
            "kernel sum over all particles, smoothed over their h")
    if h is not None and np.size(h):
        hh = np.asarray(h, float)
        note += f" (h = {hh.min() * cm:.2g}-{hh.max() * cm:.2g} cm here)"
    note += ": the two part where amounts change between neighbours on scales below h"
    fig.text(0.005, 0.005, note, fontsize=6, color="0.35")
    if title:
        fig.suptitle(title, fontsize=9)
    return fig


def plot_observables(observables, *, keys: Optional[Sequence[str]] = None,
                     titles: Optional[Sequence[str]] = None,
                     species_names: Optional[Sequence[str]] = None):
    """Time series of observables (a dict name -> TimeSeries or (time, value)), one panel
    each (at most 6): ``keys`` in that order (a scene's ``plot_observables``), with ``titles``;
    without keys, the non-constant scalar series in name order. Per-species series (T, S)
    get one line per species (labelled with ``species_names``). Returns the figure or None
    if there is nothing to plot."""
    items = []
    names = list(keys) if keys is not None else list(observables)
    for i, name in enumerate(names):
        if name not in observables:
            continue
        ts = observables[name]
        t, v = (ts.time, ts.value) if hasattr(ts, "time") else ts
        v = np.asarray(v, dtype=float)
        if v.size == 0 or v.ndim > 2 or not np.all(np.isfinite(v)):
            continue
        if keys is None and (v.ndim != 1 or np.ptp(v) == 0.0):
            continue  # constant series (dt of a fixed step, a zero ledger) tell nothing
        title = titles[i] if titles is not None and i < len(titles) else name
        items.append((name, title, np.asarray(t, dtype=float), v, getattr(ts, "unit", None)))
    items = items[:6]
    if not items:
        return None
    fig = _figure((4.0 * min(len(items), 3), 3.0 * ((len(items) + 2) // 3)))
    axes = np.atleast_1d(fig.subplots((len(items) + 2) // 3, min(len(items), 3))).ravel()
    for ax, (name, title, t, v, unit) in zip(axes, items):
        if v.ndim == 2:
            for k in range(v.shape[1]):
                label = species_names[k] if species_names and k < len(species_names) else f"[{k}]"
                ax.plot(t, v[:, k], "-", lw=1.2, label=label)
            ax.legend(fontsize=6)
        else:
            ax.plot(t, v, "-", lw=1.2)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("t (s)")
        ax.set_ylabel(f"{name}" + (f" ({unit})" if unit else ""), fontsize=8)
    for ax in axes[len(items):]:
        ax.set_visible(False)
    return fig


def _story(traj):
    """(keys, titles) of the scene's plot_observables from the file's resolved scene, or
    (None, None) when it names none."""
    po = resolved_scene(traj.scene_toml).get("plot_observables") or []
    pairs = [p for p in po if isinstance(p, (list, tuple)) and len(p) == 2]
    if not pairs:
        return None, None
    return [str(p[0]) for p in pairs], [str(p[1]) for p in pairs]


def _field_strength(d: dict) -> np.ndarray:
    """|E| at the particles: the stored field if the file has one, else the particles' field
    (jaxspark.field.electric_field with the run's softening/kernel) plus the tip's."""
    from .diagnostics import field_vectors

    e = field_vectors(d)
    return np.sqrt(np.sum(e * e, axis=1))


def _negative_counts(d: dict) -> np.ndarray:
    """Negative carriers per particle (>= 0): counts of negative species (electrons, negative
    ions); for a signed (net-charge) species, the negative part of the net count."""
    z = d["charge_numbers"][d["species"]]
    signed = np.asarray(d["signed"], bool)[d["species"]] if len(d["signed"]) else np.zeros(z.shape, bool)
    c = d["counts"]
    neg = np.where(signed, np.maximum(-c * np.sign(z), 0.0), np.where(z < 0, np.abs(c), 0.0))
    return np.where(d["alive"], neg, 0.0)


def _negative_profile(d: dict, prof):
    """(SPH curve, particle values, mask) [m^-3] of the negative carriers on the grid of ``prof``
    (None when the frame has none)."""
    import jax.numpy as jnp

    from .profiles import density_profile, particle_density

    nc = _negative_counts(d)
    if not np.any(nc > 0):
        return None
    s_k, amounts = jnp.asarray(prof.particle_radius), jnp.asarray(nc)
    h, alive = jnp.asarray(d["h"], float), np.asarray(d["alive"], bool)
    curve = density_profile(jnp.asarray(prof.radius), s_k, amounts, h, mask=jnp.asarray(alive))
    pts = np.zeros_like(nc)
    sp = np.asarray(d["species"])
    for k in np.unique(sp[nc > 0]):  # the paper's N_ik: volumes from the particle's own species
        sel = jnp.asarray((sp == k) & alive)
        pts = pts + np.asarray(particle_density(s_k, amounts, h, mask=sel))
    return np.asarray(curve), pts, nc > 0


def _references(traj) -> tuple:
    """The scene's plot_references from the file's resolved scene: ((quantity, value, label), ...)."""
    refs = resolved_scene(traj.scene_toml).get("plot_references") or []
    out = []
    for p in refs:
        if isinstance(p, (list, tuple)) and len(p) == 3:
            try:
                out.append((str(p[0]), float(p[1]), str(p[2])))
            except (TypeError, ValueError):
                continue
    return tuple(out)


def _positive_counts(d: dict) -> np.ndarray:
    """Positive ions per particle: counts of positive species; for a signed (net-charge)
    species, the positive part of the net count."""
    z = d["charge_numbers"][d["species"]]
    signed = np.asarray(d["signed"], bool)[d["species"]] if len(d["signed"]) else np.zeros(z.shape, bool)
    c = d["counts"]
    pos = np.where(signed, np.maximum(c * np.sign(z), 0.0), np.where(z > 0, c, 0.0))
    return np.where(d["alive"], pos, 0.0)


def plot_run(source, out_dir, *, frame: int = -1) -> list[str]:
    """Write the figures of a run: ``source`` is an H5MD path or a jaxspark.io.Trajectory.
    Returns the PNG paths written (fig3_particles.png, fig4_profiles.png, observables.png;
    bounded axisymmetric runs: rz_maps.png and front.png instead of fig4_profiles.png)."""
    from . import io as jio
    from .profiles import tip_profiles

    traj = jio.read_h5md(source) if isinstance(source, (str, os.PathLike)) else source
    if traj.n_frames == 0:
        raise ValueError(f"{traj.path}: the file holds no frames; nothing to plot")
    os.makedirs(out_dir, exist_ok=True)
    d = run_data(traj, frame)
    written = []
    if d["geometry"] == "1d":
        return _plot_slab_run(traj, d, out_dir)
    z_tip = d["tip"]["z"] if d["tip"] is not None else 0.0
    if d["geometry"] == "axisym":
        window = None if d["tip"] is not None else _extent(d)
        fig, _ = plot_particles(d["positions"], d["charges"], d["velocities"], alive=d["alive"],
                                window=window, z_tip=z_tip, time=d["time"],
                                tip_charge=None if d["tip"] is None else d["tip"]["charge"])
    else:
        pos2 = d["positions"][:, [0, -1]]
        fig, _ = plot_particles(np.abs(pos2) if d["geometry"] == "3d" else pos2, d["charges"],
                                d["velocities"][:, [0, -1]], alive=d["alive"],
                                window=_extent(d), time=d["time"], geometry=d["geometry"])
    path = os.path.join(os.fspath(out_dir), "fig3_particles.png")
    fig.savefig(path)
    written.append(path)
    if d["geometry"] == "axisym" and isinstance(resolved_scene(traj.scene_toml).get("boundary"), dict):
        # bounded (electrodes): the (r, z) maps and the front instead of the free-space profiles
        written.extend(_observables_png(traj, out_dir))
        written.extend(_plot_bounded_run(traj, out_dir))
        return written
    center = (0.0, z_tip) if d["geometry"] == "axisym" else tuple(np.zeros(d["positions"].shape[1]))
    prof = tip_profiles(d["positions"], _positive_counts(d), d["temperature"],
                        _field_strength(d), d["h"], alive=d["alive"], species=d["species"],
                        center=center, geometry=d["geometry"])
    about = "the tip" if (d["tip"] is not None and d["geometry"] == "axisym") else "the origin"
    fig = plot_profiles(prof, title=f"radial profiles about {about}, t = {d['time']:.3g} s",
                        distance_label=f"distance from {about} (cm)",
                        negative=_negative_profile(d, prof), references=_references(traj),
                        h=np.asarray(d["h"])[np.asarray(d["alive"], bool)])
    path = os.path.join(os.fspath(out_dir), "fig4_profiles.png")
    fig.savefig(path)
    written.append(path)
    written.extend(_observables_png(traj, out_dir))
    return written


def _observables_png(traj, out_dir) -> list[str]:
    """observables.png of the file's observables (the scene's story), if any."""
    if not traj.observables:
        return []
    keys, titles = _story(traj)
    fig = plot_observables(traj.observables, keys=keys, titles=titles,
                           species_names=traj.species_names)
    if fig is None:
        return []
    path = os.path.join(os.fspath(out_dir), "observables.png")
    fig.savefig(path)
    return [path]


# --- bounded axisymmetric runs (the streamer benchmark): (r, z) maps and the front ------------

#: frames drawn in the (r, z) maps of a bounded run (evenly spaced over the file)
RZ_FRAMES = 4


def _file_scene(traj):
    """The run's scene rebuilt from the file (registered name + overrides), or None."""
    import tomllib

    try:
        spec = tomllib.loads(traj.scene_toml or "")
        from . import scenes

        return scenes.get(spec["scene"], **spec.get("overrides", {}))
    except Exception:  # noqa: BLE001 -- an unknown / changed scene: no mesh field, SPH |E| instead
        return None


def rz_frames(traj, frames=None, *, scene=None) -> list[dict]:
    """Per frame of a bounded axisymmetric run (numpy, SI): time, positions, h, alive, the
    electron amounts (negative carriers of a charge number -1 species named "e", else all
    negative carriers) and |E|: the mesh field of ``scene`` (default: rebuilt from the file)
    as (r nodes, z nodes, |E| (nr, nz)), or None without a scene (then :func:`plot_rz_maps`
    interpolates the particles' |E|)."""
    import jax

    from .state import make_state

    n = traj.n_frames
    if frames is None:
        frames = sorted(set(np.linspace(0, n - 1, min(RZ_FRAMES, n)).round().astype(int).tolist()))
    scene = _file_scene(traj) if scene is None else scene
    names = list(traj.species_names or [])
    field_fn = None
    if scene is not None and scene.boundary is not None:
        from .bounded import mesh_field

        def _mag(st):
            (e0, e1), (x0, x1) = mesh_field(scene, st)
            return jnp.sqrt(e0 * e0 + e1 * e1), x0, x1

        import jax.numpy as jnp

        field_fn = jax.jit(_mag)
    out = []
    for f in frames:
        d = run_data(traj, int(f))
        sp = d["species"]
        e_sp = [i for i, nm in enumerate(names) if nm == "e"]
        ne = (np.where(d["alive"] & np.isin(sp, e_sp), np.abs(d["counts"]), 0.0) if e_sp
              else _negative_counts(d))
        row = {"time": d["time"], "positions": d["positions"], "h": d["h"], "alive": d["alive"],
               "electrons": ne, "field_mesh": None, "field_particles": None}
        if field_fn is not None:
            st = make_state(d["positions"], d["counts"], geometry="axisym",
                            species=sp.astype(np.int32), h=d["h"])
            st = st._replace(alive=jnp.asarray(d["alive"]))
            mag, x0, x1 = field_fn(st)
            row["field_mesh"] = (np.asarray(x0), np.asarray(x1), np.asarray(mag))
        else:
            row["field_particles"] = _field_strength(d)
        out.append(row)
    return out


def state_frame(scene, state, *, electron_species: int = 0) -> dict:
    """One frame for :func:`plot_rz_maps` from a live State of a bounded axisymmetric scene
    (numpy, SI): the electron amounts of species ``electron_species`` and the scene's mesh |E|."""
    import jax
    import jax.numpy as jnp

    from .bounded import mesh_field

    (e0, e1), (x0, x1) = jax.jit(lambda s: mesh_field(scene, s))(state)
    sp = np.asarray(state.species)
    alive = np.asarray(state.alive, bool)
    return {"time": float(state.time), "positions": np.asarray(state.positions, float),
            "h": np.asarray(state.h, float), "alive": alive,
            "electrons": np.where(alive & (sp == electron_species), np.abs(np.asarray(state.counts)), 0.0),
            "field_mesh": (np.asarray(x0), np.asarray(x1), np.asarray(jnp.sqrt(e0 * e0 + e1 * e1))),
            "field_particles": None}


def plot_rz_maps(frames, *, domain, n_grid: int = 160, r_max: Optional[float] = None,
                 overlay: bool = False, kernel: str = "cubic", title: Optional[str] = None,
                 density_decades: float = 6.0):
    """The benchmark paper's maps: electron density n_e (top row, log colour scale, m^-3) and
    |E| (bottom row, MV/m) in the (r, z) plane at each frame of ``frames`` (see
    :func:`rz_frames`), r mirrored to -r about the symmetry axis. n_e is the SPH reconstruction
    of the electron rings on an n_grid-row grid (:func:`jaxspark.rz_maps.sph_density_map`);
    |E| the mesh field when the frame has it, else the kernel-weighted mean of the particles'
    |E|. domain ((0, R), (z0, z1)) m; r_max: the radius shown (default R / 3); overlay: the
    electron particles as dots. Axes in mm, times in ns. Returns the figure."""
    from matplotlib.colors import LogNorm

    from .rz_maps import grid_centres, shepard_map, sph_density_map

    (_, R), (z0, z1) = domain
    r_show = float(R) / 3.0 if r_max is None else float(r_max)
    nz = int(n_grid)
    nr = max(8, int(round(nz * r_show / (z1 - z0))))
    rg = grid_centres(0.0, r_show, nr)
    zg = grid_centres(z0, z1, nz)
    mm = 1e3
    k = len(frames)
    fig = _figure((2.3 * k + 1.2, 8.0))
    axes = np.asarray(fig.subplots(2, k, sharex=True, sharey=True, squeeze=False))
    maps_n, maps_e = [], []
    for fr in frames:
        maps_n.append(sph_density_map(rg, zg, fr["positions"], fr["electrons"], fr["h"],
                                      kernel=kernel, mask=fr["alive"]))
        if fr.get("field_mesh") is not None:
            x0, x1, mag = fr["field_mesh"]
            maps_e.append((np.asarray(x0), np.asarray(x1), np.asarray(mag)))
        else:
            mag = shepard_map(rg, zg, fr["positions"], fr["field_particles"], fr["h"],
                              kernel=kernel, mask=fr["alive"])
            maps_e.append((rg, zg, mag))
    top = max(float(np.nanmax(m)) for m in maps_n) if maps_n else 1.0
    top = top if top > 0 else 1.0
    norm_n = LogNorm(vmin=top * 10.0 ** (-density_decades), vmax=top)
    e_max = max(float(np.nanmax(m[2])) for m in maps_e) * 1e-6 if maps_e else 1.0

    def mirrored(r, m):
        return np.concatenate([-r[::-1], r]), np.concatenate([m[::-1], m], axis=0)

    im_n = im_e = None
    for i, fr in enumerate(frames):
        rr, nn = mirrored(rg, maps_n[i])
        a = axes[0, i]
        im_n = a.pcolormesh(rr * mm, zg * mm, np.maximum(nn, norm_n.vmin).T, norm=norm_n,
                            cmap="viridis", shading="nearest")
        if overlay:
            sel = fr["alive"] & (fr["electrons"] > 0) & (fr["positions"][:, 0] <= r_show)
            p = fr["positions"][sel]
            a.plot(np.concatenate([p[:, 0], -p[:, 0]]) * mm, np.concatenate([p[:, 1], p[:, 1]]) * mm,
                   ",", color="w", alpha=0.5)
        a.set_title(f"t = {fr['time'] * 1e9:.2f} ns", fontsize=9)
        r_e, z_e, m_e = maps_e[i]
        keep = r_e <= r_show * (1 + 1e-9) + (r_e[1] - r_e[0] if r_e.size > 1 else 0.0)
        rr, ee = mirrored(r_e[keep], m_e[keep])
        im_e = axes[1, i].pcolormesh(rr * mm, z_e * mm, ee.T * 1e-6, vmin=0.0, vmax=e_max,
                                     cmap="inferno", shading="nearest")
        axes[1, i].set_xlabel("r (mm)")
        for a in axes[:, i]:
            a.set_xlim(-r_show * mm, r_show * mm)
            a.set_ylim(z0 * mm, z1 * mm)
            a.set_aspect("equal")
    axes[0, 0].set_ylabel("z (mm)")
    axes[1, 0].set_ylabel("z (mm)")
    if im_n is not None:
        fig.colorbar(im_n, ax=list(axes[0]), label="electron density n$_e$ (m$^{-3}$)", shrink=0.8)
        fig.colorbar(im_e, ax=list(axes[1]), label="|E| (MV/m)", shrink=0.8)
    src = ("mesh field" if frames and frames[0].get("field_mesh") is not None
           else "particles' |E|, SPH-weighted")
    fig.text(0.005, 0.005, f"n$_e$: SPH reconstruction of the electron particles (ring kernel, "
             f"mirrored at the axis); |E|: {src}; r mirrored to -r", fontsize=6, color="0.35")
    if title:
        import textwrap

        fig.suptitle(textwrap.fill(title, 40 + 25 * k), fontsize=9)
    return fig


def plot_front(observables, *, gap: Optional[float] = None, title: Optional[str] = None):
    """max|E| (MV/m) and its z (mm) against t (ns), and (when ``gap`` [m] is given) the
    streamer length L = gap - z(max|E|) with the front velocity dL/dt (10^5 m/s, centred
    differences) -- the benchmark's diagnostics. ``observables``: {name: TimeSeries or (t, v)}
    with max_field and max_field_z. Returns the figure, or None without them."""
    def series(name):
        ts = observables.get(name)
        if ts is None:
            return None
        t, v = (ts.time, ts.value) if hasattr(ts, "time") else ts
        return np.asarray(t, float), np.asarray(v, float)

    mf, mz = series("max_field"), series("max_field_z")
    if mf is None or mz is None:
        return None
    panels = 3 if gap is not None else 2
    fig = _figure((4.0 * panels, 3.2))
    axes = fig.subplots(1, panels)
    axes[0].plot(mf[0] * 1e9, mf[1] * 1e-6, "-", lw=1.2)
    axes[0].set_xlabel("t (ns)")
    axes[0].set_ylabel("max |E| (MV/m)")
    axes[0].set_title("maximum field", fontsize=9)
    for a in axes:
        a.ticklabel_format(axis="y", useOffset=False)
    axes[1].plot(mz[0] * 1e9, mz[1] * 1e3, "-", lw=1.2)
    axes[1].set_xlabel("t (ns)")
    axes[1].set_ylabel("z of max |E| (mm)")
    axes[1].set_title("position of the maximum field", fontsize=9)
    if gap is not None:
        t, L = mz[0], float(gap) - mz[1]
        ax = axes[2]
        ax.plot(t * 1e9, L * 1e3, "-", lw=1.2, color="tab:green")
        ax.set_xlabel("t (ns)")
        ax.set_ylabel("streamer length L (mm)", color="tab:green")
        if t.size >= 3:
            v = np.gradient(L, t)
            tw = ax.twinx()
            tw.plot(t * 1e9, v * 1e-5, ":", lw=1.0, color="tab:purple")
            tw.set_ylabel("dL/dt (10$^5$ m/s)", color="tab:purple")
        ax.set_title("length = gap - z(max |E|)", fontsize=9)
    if title:
        fig.suptitle(title, fontsize=9)
    return fig


def _plot_bounded_run(traj, out_dir) -> list[str]:
    """rz_maps.png (n_e and |E| at up to RZ_FRAMES times) and front.png (max|E|, its z, L)."""
    res = resolved_scene(traj.scene_toml)
    box = res["boundary"].get("box") or res.get("domain")
    domain = ((float(box[0][0]), float(box[0][1])), (float(box[1][0]), float(box[1][1])))
    desc = str(res.get("description") or res.get("name") or "bounded axisymmetric run")
    written = []
    frames = rz_frames(traj)
    fig = plot_rz_maps(frames, domain=domain, title=desc)
    path = os.path.join(os.fspath(out_dir), "rz_maps.png")
    fig.savefig(path)
    written.append(path)
    if traj.observables:
        fig = plot_front(traj.observables, gap=domain[1][1] - domain[1][0], title=desc)
        if fig is not None:
            path = os.path.join(os.fspath(out_dir), "front.png")
            fig.savefig(path)
            written.append(path)
    return written


def _plot_slab_run(traj, d: dict, out_dir) -> list[str]:
    """geometry "1d": counts per sheet (m^-2) of every species against x, and the observables."""
    x = np.asarray(d["positions"], float)[:, 0]
    c = np.abs(np.asarray(d["counts"], float))
    fig = _figure((7.0, 4.0))
    ax = fig.subplots()
    for s in np.unique(d["species"]):
        m = d["alive"] & (d["species"] == s) & (c > 0)
        o = np.argsort(x[m])
        ax.semilogy(x[m][o], c[m][o], ".-", ms=2, lw=0.6, label=f"species {int(s)}")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("|counts| per sheet (m^-2)")
    ax.set_title(f"sheets, t = {d['time']:.3g} s")
    ax.legend(fontsize=8)
    written = [os.path.join(os.fspath(out_dir), "fig3_particles.png")]
    fig.savefig(written[0])
    if traj.observables:
        keys, titles = _story(traj)
        fig = plot_observables(traj.observables, keys=keys, titles=titles,
                               species_names=traj.species_names)
        if fig is not None:
            written.append(os.path.join(os.fspath(out_dir), "observables.png"))
            fig.savefig(written[-1])
    return written


def _extent(d: dict):
    pos = d["positions"][d["alive"]] if np.any(d["alive"]) else d["positions"]
    lo, hi = pos.min(axis=0), pos.max(axis=0)
    span = float(np.max(hi - lo)) or 1.0
    r0 = 0.0 if d["geometry"] == "axisym" else float(lo[0]) - 0.05 * span
    return ((r0, r0 + 1.1 * span), (float(lo[-1]) - 0.05 * span, float(lo[-1]) + 1.05 * span))
