"""Reaction products created where the reaction happens (Solver.chemistry_coupling
"kernel_local"): placement within the host particle's own support, and spawning.

A reaction j is counted at the particles k of its host species (its first tracked reactant,
else its first product) as ev_kj = xi_kj V_k events (xi: the amount integrated at k's own
densities, m^-3; V_k = 1/N_k, m^d). Every other species s it changes is booked within k's own
support, with the weights of k's kernel, w_kl = W(|x_k - x_l|, h_k) (no self pair):

- with Solver.product_companion f > 0, a product (nu_sj > 0) whole onto k's companion, the
  nearest species-s particle with h_l = h_k within f h_k (:func:`companions`); a host without
  one whose product exceeds COMPANION_SPAWN_FRACTION of its count spawns it at x_k with h_k,
  so an avalanche's charge is neutral where it forms; otherwise, and with f = 0:
- a product (nu_sj > 0) onto the species-s particles l with w_kl > 0: dc_l += P_ks w_kl /
  sum_l' w_kl', P_ks = sum_j nu_sj ev_kj, so what arrives is exactly what k made;
- where no species-s particle lies within k's support, P_ks is a new particle of species s
  at x_k (h = h_k, at the gas temperature) taken from a free slot (State.alive = False,
  jaxspark.capacity); when no slot is left ``spawn_overflow`` is set and the driver grows the
  State outside jit and recomputes the chunk (never a dropped product);
- a consumed reactant (nu_sj < 0), with f > 0, from k's companion of species s (up to its
  count), so a reaction at a host with companions changes only the host and its companions
  (their net charge is kept where it forms); the rest, and all with f = 0, from the species-s
  particles within k's support, weights w_kl |c_l|; where there is none the event is not made
  (its rate had no such reactant).

So charge and every species' count close to round-off, and a reaction displaces charge by at
most k's support radius (2 h_k for the cubic kernel); the count-weighted centroid of what it
books lies within h_k of x_k when the carriers surround k. Geometries: 1d, 2d, 3d and
axisym ((r, z) distances; the normalisation makes the totals exact whatever the weights).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import capacity
from .state import State

__all__ = ["SpawnInfo", "reaction_hosts", "spawn_pairs", "host_kernel_sums", "companions", "local_changes",
           "check_mechanism_species", "check_rates"]


class SpawnInfo(NamedTuple):
    """What the spawning of one chemistry stage did: spawned (S,) new particles per species;
    overflow (bool): products needed more free slots than the State has (the step must be
    recomputed on a grown State); need (P,) bool: which (species, host) pairs of
    :func:`spawn_pairs` asked for a slot this step."""

    spawned: jax.Array
    overflow: jax.Array
    need: jax.Array


def reaction_hosts(mech) -> tuple:
    """Host species index of every reaction: its first tracked reactant (else first product)."""
    nu = np.asarray(mech.stoichiometry)
    hosts = []
    for j, ix in enumerate(mech.reactant_indices):
        hosts.append(int(ix[0]) if ix else int(np.argmax(nu[:, j] > 0)))
    return tuple(hosts)


def spawn_pairs(mech) -> tuple:
    """((product species s, host species hs, reactions (j, ...)), ...): every species a
    reaction produces off its host, grouped by host (the pairs that may spawn particles)."""
    nu = np.asarray(mech.stoichiometry)
    hosts = reaction_hosts(mech)
    S, R = nu.shape
    out = []
    for s in range(S):
        for hs in sorted({hosts[j] for j in range(R) if nu[s, j] > 0 and hosts[j] != s}):
            js = tuple(j for j in range(R) if hosts[j] == hs and nu[s, j] > 0)
            out.append((s, hs, js))
    return tuple(out)


def host_kernel_sums(scene, state: State, pairs):
    """(gather, scatter) with w_kl = W(|x_k - x_l|, h_k), the host k's own kernel, over the
    neighbour pairs ``pairs`` (2, P) (no self pair). gather(vals (N, m), mask_l (N,)) -> (N, m):
    sum over l in the mask of w_kl vals_l at every k; scatter(coef (N, m), mask_k) -> (N, m):
    sum over k in the mask of coef_k w_kl at every l (the exact transpose: totals kept)."""
    from .geometry import kernel_dim
    from .kernels import get_kernel

    n = state.positions.shape[0]
    K = get_kernel(scene.solver.sph_kernel)
    a = jnp.clip(pairs[0], 0, n - 1).astype(jnp.int32)
    b = jnp.clip(pairs[1], 0, n - 1).astype(jnp.int32)
    valid = (pairs[0] < n) & (pairs[1] < n) & (pairs[0] >= 0) & (pairs[1] >= 0) & (a != b)
    valid = valid & state.alive[a] & state.alive[b]
    d = state.positions[a] - state.positions[b]
    s2 = jnp.sum(d * d, axis=-1)
    r = jnp.where(s2 > 0, jnp.sqrt(jnp.where(s2 > 0, s2, 1.0)), 0.0)
    w = jnp.where(valid, K.w(r, state.h[a], kernel_dim(scene.geometry)), 0.0)
    seg_a = jnp.where(valid, a, n)
    seg_b = jnp.where(valid, b, n)

    def gather(vals, mask_l):
        wl = jnp.where(mask_l[b], w, 0.0)
        return jax.ops.segment_sum(wl[:, None] * vals[b], seg_a, num_segments=n)

    def scatter(coef, mask_k):
        wk = jnp.where(mask_k[a], w, 0.0)
        return jax.ops.segment_sum(wk[:, None] * coef[a], seg_b, num_segments=n)

    return gather, scatter


# a host without a companion spawns one when a step's product exceeds this fraction of its own
# count; smaller products go onto the carriers within its support
COMPANION_SPAWN_FRACTION = 1e-3
# a companion shares the host's kernel: |h_l - h_k| <= this x h_k (a spawned one has h_k exactly)
COMPANION_H_RTOL = 1e-6


def companions(state: State, pairs, mask_s, frac: float):
    """(N,) int32: for every particle k the nearest particle l in ``mask_s`` with k's kernel,
    |h_l - h_k| <= COMPANION_H_RTOL h_k, within |x_l - x_k| <= frac h_k (ties: the lowest
    index); N where there is none. Over the neighbour pairs ``pairs`` (2, P). A kernel that
    differs by a fraction f leaves f of the pair's charge unscreened where it forms: a
    companion must share h, not only lie near."""
    n = state.positions.shape[0]
    a = jnp.clip(pairs[0], 0, n - 1).astype(jnp.int32)
    b = jnp.clip(pairs[1], 0, n - 1).astype(jnp.int32)
    valid = (pairs[0] < n) & (pairs[1] < n) & (pairs[0] >= 0) & (pairs[1] >= 0) & (a != b)
    valid = valid & state.alive[a] & state.alive[b] & mask_s[b]
    d = jax.lax.stop_gradient(state.positions[a] - state.positions[b])
    r = jnp.sqrt(jnp.sum(d * d, axis=-1))
    ha = jax.lax.stop_gradient(state.h[a])
    hb = jax.lax.stop_gradient(state.h[b])
    ok = valid & (r <= frac * ha) & (jnp.abs(hb - ha) <= COMPANION_H_RTOL * ha)
    seg = jnp.where(ok, a, n)
    big = jnp.asarray(jnp.inf, r.dtype)
    rmin = jax.ops.segment_min(jnp.where(ok, r, big), seg, num_segments=n + 1)[:n]
    best = ok & (r <= rmin[a])
    idx = jax.ops.segment_min(jnp.where(best, b, n), jnp.where(best, a, n), num_segments=n + 1)[:n]
    return jnp.minimum(idx, n).astype(jnp.int32)


def local_changes(scene, mech, state: State, volume, amounts, pairs):
    """(count changes dc (N,), spawned rows: (slots (N P,), counts (N P,), species (N P,)),
    SpawnInfo) of one chemistry stage from per-reaction amounts xi (N, R) m^-3 (module
    docstring). The caller writes dc and then the spawned rows (:func:`apply_spawns`)."""
    nu = np.asarray(mech.stoichiometry)  # (S, R)
    hosts = reaction_hosts(mech)
    S, R = nu.shape
    n = state.positions.shape[0]
    gather, scatter = host_kernel_sums(scene, state, pairs)
    masks = [(state.species == s) & state.alive for s in range(S)]
    c = state.counts
    ev = jnp.where(state.alive[:, None], amounts * volume[:, None], 0.0)
    # carriers within k's support of every species: (sum w_kl, sum w_kl |c_l|)
    cols = jnp.concatenate([jnp.where(masks[s][:, None], jnp.stack([jnp.ones_like(c), jnp.abs(c)], -1), 0.0)
                            for s in range(S)], axis=-1)
    got = gather(cols, state.alive)
    norm_w = [got[:, 2 * s] for s in range(S)]
    norm_c = [got[:, 2 * s + 1] for s in range(S)]
    # an event needs its host and a carrier of every consumed non-host reactant
    feasible = []
    for j in range(R):
        ok = masks[hosts[j]]
        for s in range(S):
            if nu[s, j] < 0 and s != hosts[j]:
                ok = ok & (norm_c[s] > 0)
        feasible.append(ok)
    ev = jnp.where(jnp.stack(feasible, axis=-1), ev, 0.0)
    dc = jnp.zeros_like(c)
    for j in range(R):  # the host's own change
        h = hosts[j]
        if nu[h, j] != 0:
            dc = dc + jnp.where(masks[h], nu[h, j] * ev[:, j], 0.0)
    coefs, targets = [], []
    frac = float(getattr(scene.solver, "product_companion", 0.0))
    comp_of = {}

    def comp(s):  # k's companion of species s (N where none), computed once per species
        if s not in comp_of:
            comp_of[s] = companions(state, pairs, masks[s], frac)
        return comp_of[s]

    # consumed reactants off the host: from k's companion (up to its count) with f > 0, the
    # rest from carriers within k's support, weights w |c|
    for s in range(S):
        for hs in sorted({hosts[j] for j in range(R) if nu[s, j] < 0 and hosts[j] != s}):
            cons = sum(nu[s, j] * ev[:, j] for j in range(R) if hosts[j] == hs and nu[s, j] < 0)
            cons = jnp.where(masks[hs], cons, 0.0)
            if frac > 0:
                cs = comp(s)
                has_c = masks[hs] & (cs < n)
                avail = jnp.abs(c[jnp.minimum(cs, n - 1)])
                take = jnp.where(has_c, jnp.maximum(cons, -avail), 0.0)
                dc = dc + jax.ops.segment_sum(take, jnp.where(has_c, cs, n), num_segments=n + 1)[:n]
                cons = cons - take
            a_c = jnp.where(norm_c[s] > 0, cons / jnp.where(norm_c[s] > 0, norm_c[s], 1.0), 0.0)
            coefs.append(jnp.where(masks[hs], a_c, 0.0))
            targets.append((s, True))
    # products off the host: onto its companion, onto carriers within k's support, or
    # spawned at x_k
    pairs_sp = spawn_pairs(mech)
    spawn_amount = []
    for s, hs, js in pairs_sp:
        prod = sum(nu[s, j] * ev[:, j] for j in js)
        prod = jnp.where(masks[hs], prod, 0.0)
        has = norm_w[s] > 0
        if frac > 0:
            cs = comp(s)
            has_c = masks[hs] & (cs < n)
            dc = dc + jax.ops.segment_sum(jnp.where(has_c, prod, 0.0), jnp.where(has_c, cs, n),
                                          num_segments=n + 1)[:n]
            prod = jnp.where(has_c, 0.0, prod)
            big = prod > COMPANION_SPAWN_FRACTION * jnp.abs(c)
            kern = has & ~big
        else:
            kern = has
        a_p = jnp.where(kern, prod / jnp.where(has, norm_w[s], 1.0), 0.0)
        coefs.append(a_p)
        targets.append((s, False))
        spawn_amount.append(jnp.where(kern, 0.0, prod))
    if coefs:
        recv = scatter(jnp.stack(coefs, axis=-1), state.alive)
        for i, (s, weighted) in enumerate(targets):
            r = recv[:, i] * (jnp.abs(c) if weighted else 1.0)
            dc = dc + jnp.where(masks[s], r, 0.0)
    dc = jnp.where(state.alive, dc, 0.0)
    P = len(pairs_sp)
    if P == 0:
        empty = jnp.zeros((0,), c.dtype)
        return dc, (jnp.zeros((0,), jnp.int32), empty, jnp.zeros((0,), jnp.int32)), SpawnInfo(
            jnp.zeros((S,), c.dtype), jnp.asarray(False), jnp.zeros((0,), bool))
    amt = jnp.stack(spawn_amount, axis=-1)            # (N, P)
    request = amt > 0
    slots, overflow = capacity.assign_slots(state.alive, request.reshape(-1))
    sp_of = jnp.asarray([s for s, _, _ in pairs_sp], jnp.int32)
    species = jnp.broadcast_to(sp_of[None, :], (n, P)).reshape(-1)
    placed = slots < n
    spawned = jax.ops.segment_sum(placed.astype(c.dtype), jnp.where(placed, species, S),
                                  num_segments=S + 1)[:S]
    info = SpawnInfo(spawned=spawned, overflow=overflow, need=jnp.any(request, axis=0))
    return dc, (slots, amt.reshape(-1), species), info


def apply_spawns(state: State, spawn) -> State:
    """``state`` with the spawned rows written: particle k's spawns at x_k with h_k, zero
    velocity and vibrational energy, at k's gas temperature (species temperature too)."""
    slots, amt, species = spawn
    if slots.shape[0] == 0:
        return state
    n = state.positions.shape[0]
    P = slots.shape[0] // n
    rep = lambda a: jnp.repeat(a, P, axis=0)  # noqa: E731  (host k's row for each of its pairs)
    rows = state._replace(
        positions=rep(state.positions), velocities=jnp.zeros_like(rep(state.velocities)),
        species=species, counts=amt, temperature=rep(state.gas_temperature),
        gas_temperature=rep(state.gas_temperature), vib_energy=jnp.zeros_like(rep(state.vib_energy)),
        h=rep(state.h), alive=jnp.ones((n * P,), bool))
    return capacity.fill(state, slots, rows)


def check_mechanism_species(scene) -> None:
    """ValueError naming the reaction and the species when a reaction of the scene's mechanism
    involves a species the scene carries and one it lacks (restricting it would drop it)."""
    from .chemistry import get_mechanism

    mech = get_mechanism(scene.chemistry) if isinstance(scene.chemistry, str) else scene.chemistry
    have = set(scene.species_names)
    tracked = set(mech.species_names)
    for r in mech.reactions:
        names = [nm for nm in r.reactants + r.products if nm in tracked]
        missing = sorted({nm for nm in names if nm not in have})
        if missing and any(nm in have for nm in names):
            raise ValueError(f"scene {scene.name!r}: reaction {r.name!r} ({r.equation}) of "
                             f"mechanism {mech.name!r} needs species {missing}, which the scene "
                             f"lacks (it carries {list(scene.species_names)})")


def check_rates(scene, mech, E_abs, N_gas, T_gas, params=None) -> None:
    """Host check: ValueError naming the reaction when a rate coefficient at the given
    conditions (arrays of the particles) is negative or not finite."""
    k = np.asarray(mech.rate_coefficients(E_abs, N_gas, T_gas, None, params))
    k = k.reshape(-1, mech.n_reactions)
    for j, r in enumerate(mech.reactions):
        col = k[:, j]
        bad = ~np.isfinite(col) | (col < 0)
        if np.any(bad):
            i = int(np.argmax(bad))
            reac = [nm for nm in r.reactants if nm in mech.species_names]
            raise ValueError(f"scene {scene.name!r}: reaction {r.name!r} ({r.equation}) has rate "
                             f"coefficient {col[i]!r} at particle {i} (|E| = "
                             f"{float(np.asarray(E_abs).reshape(-1)[i]):.4g} V/m); expected a "
                             f"finite number >= 0 (reactant species {reac})")


def spawn_error(scene, mech, need) -> str:
    """The message for products that found no carrier and no free slot: reactions and species."""
    pairs = spawn_pairs(mech)
    names = mech.species_names
    parts = []
    for (s, hs, js), q in zip(pairs, np.asarray(need, bool)):
        if q:
            rx = ", ".join(repr(mech.reactions[j].name) for j in js)
            parts.append(f"reaction {rx} at {names[hs]!r} particles makes {names[s]!r} with no "
                         f"{names[s]!r} particle within the host's support")
    return (f"scene {scene.name!r}: " + "; ".join(parts or ["products need new particles"])
            + ": spare capacity is 0 (Solver.spare_capacity), so no particle can be spawned; "
            "set Solver.spare_capacity > 0 (the driver then grows the State)")


def check_scene(scene, state: State, params, env) -> None:
    """Host checks before a run of the "kernel_local" coupling: every reaction's species are
    in the scene (:func:`check_mechanism_species`) and every rate coefficient at the initial
    state's conditions is finite and >= 0 (:func:`check_rates`)."""
    from .transport import scene_mechanism

    check_mechanism_species(scene)
    alive = np.asarray(state.alive)
    if not alive.any():
        return
    E = np.asarray(env.E_abs)[alive]
    Tg = np.asarray(state.gas_temperature)[alive]
    check_rates(scene, scene_mechanism(scene), E, np.full_like(E, scene.gas.number_density), Tg,
                params.get("chemistry"))
