"""Hilbert keys (jaxspark.field.hilbert) and the locality of the tree built on them.

The defining properties of the Hilbert curve, checked on full grids: consecutive cells share a
face (steps of one cell along one axis), and every aligned run of 2^(d k) consecutive cells is a
cube (square) of side 2^k - the nesting the tree's nodes rely on. Then the reason it is used:
the leaves of equal count cut from it have bounding radii close to those of an ideal cube.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxspark.field.hilbert import hilbert_keys, hilbert_order
from jaxspark.field.morton import morton_order
from jaxspark.field import spatial_tree
from jaxspark.field.spatial_tree import build_tree, tree_layout


def _grid(d, k, seed=0):
    g = np.stack(np.meshgrid(*[np.arange(2**k)] * d, indexing="ij"), -1).reshape(-1, d).astype(float)
    return g[np.random.default_rng(seed).permutation(len(g))] + 0.5


@pytest.mark.parametrize("d,k", [(2, 5), (3, 4)])
def test_hilbert_order_steps_to_a_face_neighbour(d, k):
    g = _grid(d, k)
    p = np.asarray(jax.jit(hilbert_order)(jnp.asarray(g)))
    assert sorted(p.tolist()) == list(range(len(g)))
    steps = np.abs(np.diff(g[p], axis=0))
    assert np.all(steps.sum(axis=1) == 1.0) and np.all(steps.max(axis=1) == 1.0)
    hi, lo = hilbert_keys(jnp.asarray(g))
    key = np.asarray(hi).astype(np.uint64) << np.uint64(32) | np.asarray(lo).astype(np.uint64)
    assert np.all(np.diff(key[p].astype(np.int64)) > 0)


@pytest.mark.parametrize("d,k", [(2, 5), (3, 4)])
def test_hilbert_runs_are_nested_cubes(d, k):
    """Every aligned run of 2^(d m) cells of the order is a cube of side 2^m (m = 1 .. k-1)."""
    g = _grid(d, k, seed=1)
    s = g[np.asarray(hilbert_order(jnp.asarray(g)))]
    for m in range(1, k):
        runs = s.reshape(-1, 2 ** (d * m), d)
        side = runs.max(axis=1) - runs.min(axis=1) + 1.0
        assert np.all(side == 2.0**m), m


def test_hilbert_rejects_other_dimensions():
    with pytest.raises(ValueError, match="positions"):
        hilbert_keys(jnp.zeros((4, 1)))


def _leaf_r3_ratio(order_fn, monkeypatch, n=20000, d=3):
    """Mean leaf r^3 over that of a cube holding the same share of the unit cube (leaves of 25)."""
    monkeypatch.setattr(spatial_tree, "hilbert_order", order_fn)
    x = np.random.default_rng(2).random((n, d))
    lay = tree_layout(n, d, 25)
    t = build_tree(lay, jnp.asarray(x), jnp.ones(n))
    r = np.asarray(t.radii[-1])
    ideal = 0.5 * np.sqrt(d) * (1.0 / lay.n_leaves) ** (1.0 / d)
    return float(np.mean((r / ideal) ** 3))


def test_tree_leaves_on_the_hilbert_curve_are_compact(monkeypatch):
    """Leaves cut from the Hilbert order are nearly cubes (mean r^3 within 1.6x of a cube's);
    the same leaves cut from the Z-curve are much larger (measured 5.6x at N = 1e5), which is
    why the tree sorts along the Hilbert curve."""
    hil = _leaf_r3_ratio(hilbert_order, monkeypatch)
    mor = _leaf_r3_ratio(morton_order, monkeypatch)
    assert hil < 1.6, hil
    assert mor > 2.0 * hil, (mor, hil)
