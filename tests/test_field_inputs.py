"""Bad input to the field functions: a clear ValueError naming the argument (one test per case);
tracer inputs skip the value checks; method dispatch to the tree."""

import sys
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxspark.field import electric_field, electric_potential, field_at, potential_at

X = np.random.default_rng(0).uniform(0.1, 1.0, (6, 3))
X2 = X[:, :2]
Q = np.ones(6) * 1e-9


def test_wrong_positions_shape():
    with pytest.raises(ValueError, match=r"positions: expected shape \(N, 3\)"):
        electric_field(X2, Q)
    with pytest.raises(ValueError, match=r"positions: expected shape \(N, 2\)"):
        electric_field(X, Q, geometry="axisym")
    with pytest.raises(ValueError, match="positions"):
        electric_field(X[0], Q)


def test_wrong_charges_shape():
    with pytest.raises(ValueError, match=r"charges: expected shape \(6,\)"):
        electric_field(X, Q[:5])
    with pytest.raises(ValueError, match="charges"):
        electric_potential(X, Q[:, None])


def test_unknown_geometry():
    with pytest.raises(ValueError, match="geometry: unknown value '4d'"):
        electric_field(X, Q, geometry="4d")
    with pytest.raises(ValueError, match=r"expected shape \(N, 1\) of \(x,\) for geometry '1d'"):
        electric_field(X, Q, geometry="1d")


def test_unknown_kernel():
    with pytest.raises(ValueError, match="kernel: unknown value 'gaussian'"):
        electric_field(X, Q, kernel="gaussian", h=0.1)


def test_unknown_method():
    with pytest.raises(ValueError, match="method: unknown value 'fmm'"):
        electric_field(X, Q, method="fmm")


def test_negative_h():
    with pytest.raises(ValueError, match="h: expected finite smoothing lengths > 0"):
        electric_field(X, Q, kernel="cubic", h=-0.1)
    with pytest.raises(ValueError, match="h:"):
        electric_field(X, Q, kernel="cubic", h=np.array([0.1, 0.1, 0.0, 0.1, 0.1, 0.1]))


def test_missing_or_misshapen_h():
    with pytest.raises(ValueError, match="h: a smoothing length"):
        electric_field(X, Q, kernel="cubic")
    with pytest.raises(ValueError, match=r"h: expected a scalar or shape \(6,\)"):
        electric_field(X, Q, kernel="cubic", h=np.ones(5))


def test_negative_softening():
    with pytest.raises(ValueError, match="softening: expected a finite length >= 0"):
        electric_field(X, Q, softening=-1e-3)
    with pytest.raises(ValueError, match="softening: expected a scalar"):
        electric_field(X, Q, softening=np.ones(6))


def test_softening_with_kernel():
    with pytest.raises(ValueError, match="softening: must be 0 when kernel"):
        electric_field(X, Q, softening=0.01, kernel="cubic", h=0.1)


def test_nan_positions():
    x = X.copy()
    x[2, 1] = np.nan
    with pytest.raises(ValueError, match="positions: expected finite coordinates"):
        electric_field(x, Q)


def test_inf_positions():
    x = X.copy()
    x[4, 0] = np.inf
    with pytest.raises(ValueError, match="positions: expected finite coordinates"):
        electric_potential(x, Q)


def test_negative_radius_axisym():
    x = X2.copy()
    x[1, 0] = -0.01
    with pytest.raises(ValueError, match="positions: axisym radius r must be >= 0"):
        electric_field(x, Q, geometry="axisym")
    with pytest.raises(ValueError, match="targets: axisym radius"):
        field_at(np.array([[-1.0, 0.0]]), X2, Q, geometry="axisym")


def test_bad_mask():
    with pytest.raises(ValueError, match=r"mask: expected shape \(6,\)"):
        electric_field(X, Q, mask=np.ones(5, bool))
    with pytest.raises(ValueError, match="mask: expected dtype bool"):
        electric_field(X, Q, mask=np.ones(6))


def test_bad_targets():
    with pytest.raises(ValueError, match=r"targets: expected shape \(N, 3\)"):
        field_at(np.ones((4, 2)), X, Q)
    with pytest.raises(ValueError, match="target_h"):
        potential_at(X, X, Q, kernel="cubic", h=0.1, target_h=np.ones(6))


def test_tracers_skip_value_checks():
    """Under jit / grad the value checks are skipped (tracers), the shape checks still apply."""
    f = jax.jit(lambda x, q, h: electric_field(x, q, kernel="cubic", h=h))
    assert f(X, Q, 0.1).shape == (6, 3)
    g = jax.grad(lambda h: electric_field(X, Q, kernel="cubic", h=h).sum())(0.1)
    assert np.isfinite(float(g))
    with pytest.raises(ValueError, match="charges"):
        f(X, Q[:5], 0.1)


def test_method_tree_dispatch(monkeypatch):
    """method="tree" calls jaxspark.field.tree.tree_electric_field with the documented keywords;
    method="auto" asks tree.choose_method."""
    calls = []
    fake = types.ModuleType("jaxspark.field.tree")

    def tree_electric_field(positions, charges, **kw):
        calls.append(kw)
        return jnp.zeros_like(positions)

    fake.tree_electric_field = tree_electric_field
    fake.choose_method = lambda n, geometry: "tree"
    import jaxspark.field as F

    monkeypatch.setitem(sys.modules, "jaxspark.field.tree", fake)
    monkeypatch.setattr(F, "tree", fake, raising=False)
    electric_field(X, Q, method="tree", theta=0.7, kernel="cubic", h=0.1)
    electric_field(X, Q, method="auto")
    assert calls[0] == dict(geometry="3d", softening=0.0, kernel="cubic", h=0.1, theta=0.7, mask=None)
    assert len(calls) == 2
    with pytest.raises(ValueError, match="method: 'tree' has no potential"):
        electric_potential(X, Q, method="tree")
