"""Figures: Fig. 3 (window, marker sizes, velocity segments), Fig. 4, and plot_run on a real
H5MD file written by jaxspark.io."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxspark import plot, units


def test_marker_sizes_are_log_charge_and_monotone():
    q = np.array([1e-18, -1e-17, 1e-15, -3e-13, 0.0])
    s = plot.marker_sizes(q, scale=3.0, min_size=1.0)
    # diameter = 3 log10(|Q| / (min|Q| / 10)): 3, 6, 12, 3 (2 + log10 3) + 12; zero -> 1
    np.testing.assert_allclose(s[:4], 3 * np.log10(np.abs(q[:4]) / 1e-19), rtol=1e-12)
    assert s[4] == 1.0
    order = np.argsort(np.abs(q[:4]))
    assert np.all(np.diff(s[:4][order]) > 0)
    with pytest.raises(ValueError, match="charges"):
        plot.marker_sizes(np.ones((2, 2)))
    with pytest.raises(ValueError, match="q_ref"):
        plot.marker_sizes(q, q_ref=-1.0)


def test_fig3_window_markers_and_segments():
    rng = np.random.default_rng(0)
    n = 60
    pos = np.stack([rng.uniform(0, 0.06, n), rng.uniform(-0.03, 0.03, n)], axis=1)
    q = rng.choice([-1, 1], n) * 10 ** rng.uniform(-12, -9, n)
    v = rng.normal(size=(n, 2)) * 1e4
    fig, ax = plot.plot_particles(pos, q, v, z_tip=0.0, tip_charge=-7e-8, time=1.25e-7)
    # the 4 cm x 4 cm window next to the tip, axis on the left, in cm
    assert ax.get_xlim() == pytest.approx((0.0, 4.0))
    assert ax.get_ylim() == pytest.approx((-2.0, 2.0))
    inside = (pos[:, 0] <= 0.04) & (np.abs(pos[:, 1]) <= 0.02)
    coll = ax.collections[0]
    offsets = np.asarray(coll.get_offsets())
    assert offsets.shape[0] == inside.sum()
    np.testing.assert_allclose(offsets, pos[inside] / units.CM)
    # marker areas are the squared log-charge diameters: monotone in |Q|
    areas = np.asarray(coll.get_sizes())
    np.testing.assert_allclose(areas, plot.marker_sizes(q[inside]) ** 2)
    order = np.argsort(np.abs(q[inside]))
    assert np.all(np.diff(areas[order]) > 0)
    # one velocity segment per drawn particle, the longest 10 % of the window (0.4 cm)
    segs = [ln for ln in ax.lines if len(ln.get_xdata()) == 2]
    assert len(segs) == inside.sum()
    lengths = [np.hypot(np.diff(ln.get_xdata())[0], np.diff(ln.get_ydata())[0]) for ln in segs]
    assert max(lengths) == pytest.approx(0.4, rel=1e-9)
    with pytest.raises(ValueError, match="positions"):
        plot.plot_particles(np.ones((3, 3)), np.ones(3))


def _write_run(path, n=46):
    import jaxspark.scenes as scenes
    from jaxspark.io import H5MDWriter
    from jaxspark.toml_scene import dump_toml

    scene = scenes.get("leader-tip", n=n)
    state = scene.initial_state()
    toml = dump_toml({"scene": "leader-tip", "overrides": {"n": n}, "resolved": scene.to_dict()})
    with H5MDWriter(path, n_particles=n, geometry="axisym", species_names=scene.species_names,
                    charge_numbers=scene.charge_numbers, scene_toml=toml,
                    domain=scene.domain) as w:
        w.append(state)
        moved = state._replace(positions=state.positions * 1.01, time=jnp.asarray(1e-9),
                               step=jnp.asarray(10, jnp.int32),
                               velocities=jnp.ones_like(state.positions) * 1e3)
        w.append(moved, observables={"power": 1.0, "collisional_loss": 0.9})
    return scene, moved


def test_plot_run_writes_figures_from_an_h5md_file(tmp_path):
    path = str(tmp_path / "run.h5")
    scene, state = _write_run(path)
    out = tmp_path / "figs"
    written = plot.plot_run(path, out)
    names = sorted(os.path.basename(p) for p in written)
    assert names[:2] == ["fig3_particles.png", "fig4_profiles.png"]
    for p in written:
        with open(p, "rb") as fh:
            assert fh.read(8) == b"\x89PNG\r\n\x1a\n"
        assert os.path.getsize(p) > 10_000
    # what run_data reads back: the last frame and the fitted tip of the resolved scene
    from jaxspark import io as jio

    d = plot.run_data(jio.read_h5md(path))
    np.testing.assert_allclose(d["positions"], np.asarray(state.positions))
    assert d["tip"]["charge"] == scene.external.charge and d["time"] == pytest.approx(1e-9)
    # |E| at the particles includes the tip: at least the bare tip field is of order kV/cm
    e = plot._field_strength(d)
    assert e.shape == (46,) and np.all(np.isfinite(e)) and np.median(e) > 1e5


def test_plot_profiles_panels():
    from jaxspark.profiles import tip_profiles

    rng = np.random.default_rng(1)
    n = 46  # the shapes of plot_run's profiles (one compile)
    pos = np.stack([rng.uniform(0, 0.02, n), rng.uniform(-0.01, 0.01, n)], axis=1)
    prof = tip_profiles(pos, np.full(n, 1e6), np.full(n, 400.0), np.full(n, 3e6),
                        np.full(n, 2e-3), species=np.zeros(n, int))
    fig = plot.plot_profiles(prof)
    axes = fig.axes
    assert len(axes) == 3
    # the SPH curve of a constant field is that constant (Shepard), drawn in kV/cm
    line = [ln for ln in axes[2].lines if ln.get_linestyle() == "-"][0]
    np.testing.assert_allclose(line.get_ydata(), 30.0, rtol=1e-9)
    temp = [ln for ln in axes[1].lines if ln.get_linestyle() == "-"][0]
    np.testing.assert_allclose(temp.get_ydata(), 400.0, rtol=1e-9)


def test_fig3_labels_follow_the_geometry():
    """A 2-d scene's particle plot names x and y and draws no tip (no symmetry axis, no tip
    triangle); the axisymmetric one keeps r, z, the axis note and the tip marker."""
    rng = np.random.default_rng(1)
    pos = rng.uniform(-0.01, 0.01, (20, 2))
    q = rng.choice([-1, 1], 20) * 1e-12
    _, ax = plot.plot_particles(pos, q, window=((-0.01, 0.01), (-0.01, 0.01)), geometry="2d")
    assert ax.get_xlabel() == "x (cm)" and ax.get_ylabel() == "y (cm)"
    assert "axis" not in ax.get_xlabel() and not any(l.get_marker() == "^" for l in ax.lines)
    _, ax = plot.plot_particles(np.abs(pos), q, tip_charge=-1e-8)
    assert "symmetry axis" in ax.get_xlabel() and any(l.get_marker() == "^" for l in ax.lines)


def test_field_panel_includes_the_uniform_external_field(tmp_path):
    """A 2-d run in a uniform 50 kV/cm field with zero-charge particles: the field strength the
    plots and the summary use is the applied 5e6 V/m, not the particles' field alone."""
    from jaxspark import io as jio
    from jaxspark.state import make_state

    path = str(tmp_path / "u.h5")
    pos = np.random.default_rng(2).uniform(-1e-4, 1e-4, (8, 2))
    toml = ('scene = "x"\n[resolved]\ngeometry = "2d"\n[resolved.external]\nkind = "uniform"\n'
            'vector = [0.0, 5e6]\n[resolved.solver]\nfield_kernel = "none"\n')
    with jio.H5MDWriter(path, n_particles=8, geometry="2d", scene_toml=toml) as w:
        w.append(make_state(pos, np.zeros(8), geometry="2d"))
    e = plot._field_strength(plot.run_data(jio.read_h5md(path)))
    np.testing.assert_allclose(e, 5e6, rtol=1e-12)


def test_observables_png_shows_the_scenes_story(tmp_path):
    """observables.png shows the observables the scene names (plot_observables, with titles,
    in that order; per-species series one line per species), not the first six by name; the
    built-in leader-tip and avalanche scenes name theirs (power, loss, mean velocity / counts)."""
    from jaxspark import io as jio
    from jaxspark.scene import Scene
    from jaxspark.setup import Setup

    assert Setup(plot_observables=[["power", "P"]]).plot_observables == (("power", "P"),)
    with pytest.raises(ValueError, match="plot_observables"):
        Setup(plot_observables=(("power",),))
    src = open(os.path.join(os.path.dirname(__file__), "..", "jaxspark", "scenes",
                            "leader_tip.py")).read()
    assert all(k in src for k in ('("power"', '("collisional_loss"', '("mean_velocity"'))
    obs = {"dt": ([0, 1, 2], [1.0, 1.0, 1.0]), "power": ([0, 1, 2], [1.0, 2.0, 3.0]),
           "counts": ([0, 1, 2], [[1.0, 2.0], [2.0, 3.0], [3.0, 5.0]]),
           "ledger_count_energy": ([0, 1, 2], [0.0, 0.0, 0.0])}
    fig = plot.plot_observables(obs, keys=["counts", "power"], titles=["particles", "power"],
                                species_names=["e", "ion"])
    shown = [ax for ax in fig.axes if ax.get_visible()]
    assert [ax.get_title() for ax in shown] == ["particles", "power"]
    assert [l.get_label() for l in shown[0].lines] == ["e", "ion"]
    fig = plot.plot_observables(obs)  # no story: constant and zero series left out
    assert [ax.get_ylabel() for ax in fig.axes if ax.get_visible()] == ["power"]
    toml = ('scene = "x"\n[resolved]\nplot_observables = [["power", "power drawn"]]\n')
    path = str(tmp_path / "o.h5")
    from jaxspark.state import make_state

    with jio.H5MDWriter(path, n_particles=1, geometry="3d", scene_toml=toml) as w:
        w.append(make_state(np.zeros((1, 3)), np.ones(1)))
        w.append_observable_series({"power": [1.0, 2.0], "dt": [1.0, 1.0]}, step=[1, 2],
                                   time=[1e-9, 2e-9])
    assert plot._story(jio.read_h5md(path)) == (["power"], ["power drawn"])


def test_fig4_reference_lines_negative_carriers_and_footnote(tmp_path):
    """Fig. 4 draws the scene's reference lines (the leader tip's tip radius a = U / E_max,
    ionisation-zone edge and breakdown field; the avalanche's applied field), the negative
    carriers of a net-charge state beside the positive ions, and a footnote that says what the
    points and the line are."""
    from jaxspark.setup import Setup

    with pytest.raises(ValueError, match="plot_references"):
        Setup(plot_references=(("height", 1.0, "x"),))
    with pytest.raises(ValueError, match="plot_references"):
        Setup(plot_references=(("field", float("nan"), "x"),))
    path = str(tmp_path / "run.h5")
    scene, state = _write_run(path)
    refs = dict((lab, (q, v)) for q, v, lab in scene.plot_references)
    # the tip sphere of the scene's defaults: a = U / E_max = 1e5 V / 1.5e7 V/m
    assert refs["tip radius a"] == ("distance", pytest.approx(1e5 / 1.5e7, rel=1e-12))
    assert refs["breakdown field E_k"][0] == "field"
    assert 2.0e6 < refs["breakdown field E_k"][1] < 3.5e6  # air at 1 atm: ~26-30 kV/cm
    from jaxspark import io as jio

    traj = jio.read_h5md(path)
    assert plot._references(traj) == tuple((q, pytest.approx(v), lab)
                                           for q, v, lab in scene.plot_references)
    d = plot.run_data(traj)
    neg = plot._negative_counts(d)
    c = np.asarray(state.counts)
    np.testing.assert_allclose(neg, np.where(c < 0, -c, 0.0) * np.asarray(state.alive))
    plot.plot_run(path, tmp_path / "figs")
    from jaxspark.profiles import tip_profiles

    prof = tip_profiles(d["positions"], plot._positive_counts(d), d["temperature"],
                        np.full(46, 3e6), d["h"], species=d["species"])
    fig = plot.plot_profiles(prof, negative=plot._negative_profile(d, prof),
                             references=scene.plot_references, h=d["h"])
    ax_n, _, ax_e = fig.axes
    labels = [ln.get_label() for ln in ax_n.lines]
    assert "negative carriers (SPH)" in labels and "positive ions (SPH)" in labels
    a_cm = 1e5 / 1.5e7 / units.CM
    vlines = [ln for ln in ax_n.lines if ln.get_label() == "tip radius a"]
    assert len(vlines) == 1 and np.allclose(vlines[0].get_xdata(), a_cm)
    hline = [ln for ln in ax_e.lines if ln.get_label() == "breakdown field E_k"][0]
    np.testing.assert_allclose(hline.get_ydata(), refs["breakdown field E_k"][1] * 1e-5)
    note = " ".join(t.get_text() for t in fig.texts)
    assert "m_k N_k" in note and "h =" in note


def test_field_panel_leaves_out_the_particles_field_without_space_charge(tmp_path):
    """A scene with space_charge = false (the avalanche): the particles' own field does not act
    in the step, so the plotted |E| is the applied field alone even with charged particles."""
    from jaxspark import io as jio
    from jaxspark.state import make_state

    path = str(tmp_path / "u.h5")
    pos = np.random.default_rng(3).uniform(-1e-4, 1e-4, (8, 2))
    toml = ('scene = "x"\n[resolved]\ngeometry = "2d"\nspace_charge = false\n'
            '[resolved.external]\nkind = "uniform"\nvector = [0.0, 5e6]\n'
            '[resolved.solver]\nfield_kernel = "none"\n')
    with jio.H5MDWriter(path, n_particles=8, geometry="2d", scene_toml=toml) as w:
        w.append(make_state(pos, np.full(8, 1e-12), geometry="2d"))
    e = plot._field_strength(plot.run_data(jio.read_h5md(path)))
    np.testing.assert_allclose(e, 5e6, rtol=1e-12)


def test_summary_of_a_1d_slab_run(tmp_path):
    """geometry "1d" (sheets): the summary has no centre ball or radial density, but the sheets'
    power per area sum_k sigma_k v_k E_k with E the exact Gauss field of the sheets plus the
    applied field (computed here from the formula: E(x) = E0 + (sum_{x_j < x} s_j - sum_{x_j >
    x} s_j) / (2 eps0) for sheet charges s_j in C/m^2)."""
    from jaxspark import diagnostics
    from jaxspark import io as jio
    from jaxspark.state import make_state

    path = str(tmp_path / "s.h5")
    rng = np.random.default_rng(4)
    x = np.sort(rng.uniform(0.0, 1e-3, 6))[:, None]
    counts = rng.uniform(1e12, 2e12, 6) * rng.choice([-1.0, 1.0], 6)
    toml = ('scene = "x"\n[resolved]\ngeometry = "1d"\n[resolved.external]\nkind = "uniform"\n'
            'vector = [-1e6]\n[resolved.solver]\nfield_kernel = "none"\n'
            '[[resolved.species]]\nname = "q"\ncharge_number = 1\nsigned_counts = true\n')
    st = make_state(x, counts, geometry="1d")
    v = np.full((6, 1), 1e5)
    with jio.H5MDWriter(path, n_particles=6, geometry="1d", scene_toml=toml) as w:
        w.append(st._replace(velocities=jnp.asarray(v)))
    out = diagnostics.summary(jio.read_h5md(path))
    assert "diagnostics_error" not in out and "centre_power_W" not in out
    s = units.ELEMENTARY_CHARGE * counts
    e = np.array([-1e6 + (s[:k].sum() - s[k + 1:].sum()) / (2 * units.EPS0) for k in range(6)])
    np.testing.assert_allclose(out["particle_power_W_m2"], np.sum(s * 1e5 * e), rtol=1e-9)


def test_summary_of_a_bounded_run_leaves_out_the_free_space_field(tmp_path):
    """A bounded scene (electrodes, mesh field): the summary does not evaluate the free-space
    field and the centre power (which would be wrong there, and an O(N^2) ring sum), and says
    so."""
    from jaxspark import diagnostics
    from jaxspark import io as jio
    from jaxspark.state import make_state

    path = str(tmp_path / "b.h5")
    toml = ('scene = "x"\n[resolved]\ngeometry = "axisym"\n[resolved.boundary]\n'
            'type = "Boundary"\ngeometry = "axisym"\nbox = [[0.0, 0.01], [0.0, 0.01]]\n'
            'sides = [["r_max", "neumann", 0.0], ["z_min", "dirichlet", 0.0], '
            '["z_max", "dirichlet", 1000.0]]\n[resolved.solver]\nfield_kernel = "cubic"\n'
            '[[resolved.species]]\nname = "e"\ncharge_number = -1\n')
    x = np.array([[1e-3, 5e-3], [2e-3, 6e-3]])
    st = make_state(x, np.array([1e6, 2e6]), geometry="axisym", h=np.full(2, 1e-3))
    with jio.H5MDWriter(path, n_particles=2, geometry="axisym", scene_toml=toml) as w:
        w.append(st)
    out = diagnostics.summary(jio.read_h5md(path))
    assert "centre_power_W" not in out and "particle_power_W" not in out
    assert "bounded scene" in out["centre"]["definition"]


def _ring_lattice(spacing, fine_radius, levels):
    """Ring particles of the streamer scene's band lattice: centres (N, 2), h (N,), and the exact
    ring volumes pi (r_hi^2 - r_lo^2) (z_hi - z_lo) of their cells."""
    from jaxspark.scenes.streamer_benchmark import band_lattice

    c = band_lattice(1.25e-2, 1.25e-2, spacing, fine_radius, levels)
    r_lo, r_hi, z_lo, z_hi = c.T
    pos = np.stack([0.5 * (r_lo + r_hi), 0.5 * (z_lo + z_hi)], 1)
    vol = np.pi * (r_hi**2 - r_lo**2) * (z_hi - z_lo)
    return pos, 1.3 * np.maximum(r_hi - r_lo, z_hi - z_lo), vol, c


def test_rz_density_map_reproduces_analytic_densities():
    """The SPH (r, z) map of ring particles against the density they sample: a uniform density
    on a uniform lattice exactly (axis rows included: the mirror rings), across the lattice's
    spacing doublings within 7 % (normalised; the bare scatter sum is off by ~16 % there); the
    Gaussian seed n0 exp(-(r^2 + (z - z0)^2) / w^2) (counts = 3 x 3 Gauss cell integrals)
    converging at second order in the spacing (27 % -> 8 % of the peak from 0.2 to 0.1 mm)."""
    from jaxspark.rz_maps import grid_centres, sph_density_map
    from jaxspark.scenes.streamer_benchmark import StreamerSeed

    rg, zg = grid_centres(0.0, 1.5e-3, 15), grid_centres(8e-3, 1.15e-2, 35)
    pos, h, vol, _ = _ring_lattice(2e-4, 1.25e-2, 1)
    n = sph_density_map(rg, zg, pos, 1e18 * vol, h)
    np.testing.assert_allclose(n, 1e18, rtol=1e-3)
    pos, h, vol, _ = _ring_lattice(2e-4, 1e-3, 3)
    n = sph_density_map(rg, zg, pos, 1e18 * vol, h)
    assert np.abs(n / 1e18 - 1).max() < 0.07
    bare = sph_density_map(rg, zg, pos, 1e18 * vol, h, normalize=False)
    assert np.abs(bare / 1e18 - 1).max() > 0.1  # the normalisation is what removes it
    R, Z = np.meshgrid(rg, zg, indexing="ij")
    errs = []
    for sp in (2e-4, 1e-4):
        seed = StreamerSeed(background=0.0, spacing=sp, fine_radius=1e-3, levels=3)
        pos, h, vol, cells = _ring_lattice(sp, 1e-3, 3)

        class _Box:
            domain = ((0.0, 1.25e-2), (0.0, 1.25e-2))

        st = seed(_Box(), jax.random.PRNGKey(0))
        k = len(cells)
        ions = np.asarray(st.counts)[k:2 * k]
        got = sph_density_map(rg, zg, pos, ions, h)
        errs.append(np.abs(got - seed.ion_density(R, Z)).max() / 5e18)
    assert errs[1] < 0.1 and errs[0] / errs[1] > 3.0, errs
    with pytest.raises(ValueError, match="r_grid"):
        sph_density_map(-rg, zg, pos, ions, h)


def test_plot_run_of_a_bounded_streamer_file(tmp_path):
    """A streamer-benchmark file (two frames and the front observables) gets the (r, z) maps
    and the front chart beside the generic figures; the maps' |E| is the rebuilt scene's mesh
    field (the applied 1.5 MV/m far from the seed)."""
    import jaxspark.scenes as scenes
    from jaxspark import io as jio
    from jaxspark.io import H5MDWriter
    from jaxspark.toml_scene import dump_toml

    kw = dict(spacing=1e-3, levels=1, fine_radius=1.25e-2, mesh=16)
    scene = scenes.get("streamer-benchmark", **kw)
    state = scene.initial_state()
    n = state.positions.shape[0]
    toml = dump_toml({"scene": "streamer-benchmark", "overrides": kw, "resolved": scene.to_dict()})
    path = str(tmp_path / "s.h5")
    with H5MDWriter(path, n_particles=n, geometry="axisym", species_names=scene.species_names,
                    charge_numbers=scene.charge_numbers, scene_toml=toml, domain=scene.domain) as w:
        w.append(state)
        w.append(state._replace(time=jnp.asarray(1e-9), step=jnp.asarray(5, jnp.int32)))
        w.append_observable_series({"max_field": [3.0e6, 3.1e6, 3.3e6],
                                    "max_field_z": [9.0e-3, 8.9e-3, 8.7e-3]},
                                   step=[1, 2, 3], time=[0.1e-9, 0.5e-9, 1e-9])
    written = plot.plot_run(path, tmp_path / "figs")
    names = {os.path.basename(p) for p in written}
    assert {"fig3_particles.png", "observables.png", "rz_maps.png", "front.png"} == names
    for p in written:
        assert os.path.getsize(p) > 10_000
    frames = plot.rz_frames(jio.read_h5md(path))
    assert [f["time"] for f in frames] == [0.0, 1e-9]
    r_nodes, z_nodes, mag = frames[0]["field_mesh"]
    assert mag.shape == (r_nodes.size, z_nodes.size) == (16, 17)
    # far from the seed (outer radii) the field is the applied V / L = 1.5 MV/m
    np.testing.assert_allclose(mag[-3:], 1.5e6, rtol=0.01)
    assert mag.max() > 2e6  # the seed's field adds to it below the seed
    ne = frames[0]["electrons"]
    sp = np.asarray(state.species)
    np.testing.assert_allclose(ne[sp == 0], np.asarray(state.counts)[sp == 0])
    assert np.all(ne[sp != 0] == 0)
    fig = plot.plot_rz_maps(frames, domain=scene.domain, n_grid=24, overlay=True, title="t")
    assert fig.axes[0].get_xlim() == pytest.approx((-1.25 / 3 * 10, 1.25 / 3 * 10))  # mm, mirrored
    assert "n$_e$" in fig.axes[-2].get_ylabel() and "MV/m" in fig.axes[-1].get_ylabel()
    front = plot.plot_front({"max_field": ([1e-9, 2e-9], [3e6, 4e6]),
                             "max_field_z": ([1e-9, 2e-9], [9e-3, 8e-3])}, gap=1.25e-2)
    assert front.axes[0].get_ylabel() == "max |E| (MV/m)"
    assert front.axes[2].lines[0].get_ydata() == pytest.approx([3.5, 4.5])  # L in mm


def test_shepard_map_is_a_kernel_weighted_mean():
    """The particles' |E| fallback of the maps: a linear field f = a + b z on a uniform ring
    lattice comes back exactly (a symmetric kernel mean of a linear function) away from the
    walls; points no particle reaches are NaN."""
    from jaxspark.rz_maps import grid_centres, shepard_map

    pos, h, _, _ = _ring_lattice(5e-4, 1.25e-2, 1)
    f = 2.0e6 + 1e8 * pos[:, 1]
    rg, zg = grid_centres(0.0, 3e-3, 6), grid_centres(3e-3, 9e-3, 12)
    got = shepard_map(rg, zg, pos, f, h)
    np.testing.assert_allclose(got, 2.0e6 + 1e8 * zg[None, :] * np.ones((6, 1)), rtol=1e-9)
    far = shepard_map(np.array([0.5]), np.array([0.5]), pos, f, h)
    assert np.isnan(far).all()
