"""Species, reactions, rate laws and mechanisms: static, hashable data closed over by jit.

A :class:`Mechanism` is a tuple of :class:`Species` and a tuple of :class:`Reaction`. Each
reaction declares its reactants and products (names; background-gas names such as "M", "N2",
"O2" may appear for readability and are not tracked) and a :class:`RateLaw`. Mass action:

    r_j = k_j(E/N, N, T_gas, T_e) * exp(m_j) * prod_{s in reactants(j)} n_s        [m^-3 s^-1]
    dn_s/dt = sum_j nu_sj r_j,   nu_sj = (#s in products_j) - (#s in reactants_j)

k_j has the units m^{3(q-1)} s^-1 for q tracked reactants; any background-gas density is
already inside k_j (e.g. nu_i = alpha |W_e| for ionisation, k N for detachment by M). m_j is
the reaction's log-multiplier from the params pytree (``default_params()``: all 0.0).

Units inside. SI densities overflow float32 (n_e n_+ ~ 1e42), three-body coefficients
underflow it (~1e-43 m^6/s). Everything inside jaxspark.chemistry is therefore evaluated in
scaled units: densities in DENSITY_UNIT = 1e18 m^-3, time in TIME_UNIT = 1 ns, the field as
E/N in Td and the gas density as N / N_REF (N_REF = 2.5e25 m^-3). A rate law returns its
*scaled* coefficient k' = k * DENSITY_UNIT^(q-1) * TIME_UNIT, computed from O(1) numbers.
Every public function takes and returns SI; the conversions happen at the boundary.

Charge. A reaction whose tracked charge sum sum_s z_s changes is an error unless it says
``allow_charge_change=True``; for the rest sum_s z_s dn_s/dt = 0 identically.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, replace
from functools import cached_property
from typing import TYPE_CHECKING, NamedTuple, Optional, Sequence, Union

import jax
import jax.numpy as jnp
import numpy as np

from .._checks import did_you_mean as _nearest
from ..units import AMU, ELECTRON_MASS, ELEMENTARY_CHARGE, K_BOLTZMANN, TOWNSEND
from . import air as _air
from .tables import Table

if TYPE_CHECKING:  # shape annotations only (jaxtyping); nothing is checked at run time
    from jaxtyping import Array, ArrayLike, Bool, Float

# --- internal units ----------------------------------------------------------------------
DENSITY_UNIT = 1e18  # m^-3
TIME_UNIT = 1e-9  # s
N_REF = _air.N0_MORROW_LOWKE  # m^-3 (2.5e25), gas-density unit inside
EV = ELEMENTARY_CHARGE  # J per eV

BACKGROUND = ("M", "N2", "O2")


class Conditions(NamedTuple):
    """Local conditions in internal units: td = E/N (Td), n_rel = N / N_REF, t_gas and t_e (K)."""

    td: jax.Array
    n_rel: jax.Array
    t_gas: jax.Array
    t_e: jax.Array


def make_conditions(E_abs: Float[ArrayLike, "*batch"], N_gas: Float[ArrayLike, "*batch"], T_gas: Float[ArrayLike, "*batch"], T_e: Optional[Float[ArrayLike, "*batch"]] = None) -> Conditions:
    """SI (V/m, m^-3, K, K) -> Conditions; T_e defaults to T_gas."""
    E_abs = jnp.abs(jnp.asarray(E_abs))
    N_gas = jnp.asarray(N_gas)
    T_gas = jnp.asarray(T_gas)
    td = E_abs / (N_gas * TOWNSEND)
    t_e = T_gas if T_e is None else jnp.asarray(T_e)
    return Conditions(td, N_gas / N_REF, T_gas, t_e)


def _scale_factor(order: int) -> float:
    """DENSITY_UNIT^(q-1) * TIME_UNIT for q tracked reactants."""
    return DENSITY_UNIT ** (order - 1) * TIME_UNIT


# --- species -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Species:
    """A tracked species: name, charge number z (elementary charges), mass (kg).

    ``signed=True`` marks a signed quantity (the net-charge species): its density may be < 0
    and it is never clipped. ``energy`` (J) is the energy one entity stores (e.g. one
    vibrational quantum), used by the energy ledger.
    """

    name: str
    charge_number: int
    mass: float
    signed: bool = False
    energy: float = 0.0

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name or re.search(r"\s", self.name):
            raise ValueError(f"Species name: expected a non-empty string without spaces, got "
                             f"{self.name!r}")
        if int(self.charge_number) != self.charge_number:
            raise ValueError(f"Species {self.name!r}: charge_number must be an integer, got "
                             f"{self.charge_number!r}")
        if not (self.mass > 0 and math.isfinite(self.mass)):
            raise ValueError(f"Species {self.name!r}: mass must be > 0 kg, got {self.mass!r}")


# --- rate laws -----------------------------------------------------------------------------
class RateLaw:
    """Base of the rate laws (frozen dataclasses, so hashable and static under jit).

    ``scaled(cond, order)`` returns k' = k * DENSITY_UNIT^(order-1) * TIME_UNIT (see module
    docstring) for a reaction with ``order`` tracked reactants. ``required_order`` (None or an
    int) is checked when a Mechanism is built; ``check(where)`` validates the parameters.
    """

    required_order: Optional[int] = None

    def scaled(self, cond: Conditions, order: int):  # pragma: no cover - abstract
        raise NotImplementedError

    def check(self, where: str) -> None:
        pass


def _check_nonneg(where: str, **values):
    for k, v in values.items():
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
            raise ValueError(f"{where}: rate parameter {k} must be a finite number >= 0, got {v!r}")


def _gas_power(n_rel, g: int):
    return n_rel**g if g else jnp.ones_like(n_rel)


@dataclass(frozen=True)
class Constant(RateLaw):
    """k = k0 N^gas_order  (k0 in m^{3(q-1+gas_order)}/s)."""

    k: float
    gas_order: int = 0

    def check(self, where):
        _check_nonneg(where, k=self.k, gas_order=self.gas_order)

    def scaled(self, cond, order):
        c = self.k * N_REF**self.gas_order * _scale_factor(order)
        return c * _gas_power(cond.n_rel, self.gas_order)


@dataclass(frozen=True)
class Arrhenius(RateLaw):
    """k = A (300 K / T)^n exp(-activation_temperature / T) N^gas_order.

    T is the gas temperature (``temperature="gas"``) or the electron temperature ("electron").
    """

    A: float
    n: float = 0.0
    activation_temperature: float = 0.0
    temperature: str = "gas"
    gas_order: int = 0

    def check(self, where):
        _check_nonneg(where, A=self.A, activation_temperature=self.activation_temperature,
                      gas_order=self.gas_order)
        if self.temperature not in ("gas", "electron"):
            raise ValueError(f"{where}: temperature must be 'gas' or 'electron', got "
                             f"{self.temperature!r}")

    def scaled(self, cond, order):
        T = cond.t_gas if self.temperature == "gas" else cond.t_e
        c = self.A * N_REF**self.gas_order * _scale_factor(order)
        k = c * _gas_power(cond.n_rel, self.gas_order)
        if self.n:
            k = k * (300.0 / T) ** self.n
        if self.activation_temperature:
            k = k * jnp.exp(-self.activation_temperature / T)
        return k


@dataclass(frozen=True)
class FieldExponential(RateLaw):
    """k = A exp(-(B / (C + E/N[Td]))^2) N^gas_order  (e.g. O2- + M detachment, A = 1.24e-17
    m^3/s, B = 179, C = 8.8, gas_order = 1; Pancheshnyi 2013)."""

    A: float
    B: float
    C: float
    gas_order: int = 1

    def check(self, where):
        _check_nonneg(where, A=self.A, B=self.B, C=self.C, gas_order=self.gas_order)

    def scaled(self, cond, order):
        c = self.A * N_REF**self.gas_order * _scale_factor(order)
        return c * _gas_power(cond.n_rel, self.gas_order) * jnp.exp(
            -((self.B / (self.C + cond.td)) ** 2))


_ML_PROCESSES = ("ionization", "attachment2", "attachment3")


@dataclass(frozen=True)
class MorrowLowke(RateLaw):
    """Electron-impact frequency from the Morrow–Lowke fits: process "ionization"
    (alpha |W_e|), "attachment2" (eta2 |W_e|) or "attachment3" (eta3 |W_e|), in 1/s."""

    process: str
    required_order = 1

    def check(self, where):
        if self.process not in _ML_PROCESSES:
            raise ValueError(f"{where}: MorrowLowke process must be one of {_ML_PROCESSES}, "
                             f"got {self.process!r}")

    def scaled(self, cond, order):
        nu_i, nu_a2, nu_a3 = _air.ml_frequencies_per_ns(cond.td, cond.n_rel)
        return {"ionization": nu_i, "attachment2": nu_a2, "attachment3": nu_a3}[self.process]


@dataclass(frozen=True)
class AnalyticAir(RateLaw):
    """Electron-impact frequency of the analytic air model: "ionization" (alpha mu E) or
    "attachment" (eta mu E), in 1/s."""

    process: str
    required_order = 1

    def check(self, where):
        if self.process not in ("ionization", "attachment"):
            raise ValueError(f"{where}: AnalyticAir process must be 'ionization' or "
                             f"'attachment', got {self.process!r}")

    def scaled(self, cond, order):
        nu_i, nu_a = _air.analytic_frequencies_per_ns(cond.td, cond.n_rel)
        return nu_i if self.process == "ionization" else nu_a


def _drift_m_per_ns(drift: Union[str, Table], td):
    if isinstance(drift, Table):
        # W = (mu N) (E/N) = muN * td * 1e-21 m/s -> m/ns: x 1e-9
        return drift.evaluate(td, scale=TOWNSEND * TIME_UNIT) * td
    if drift == "morrow_lowke":
        return _air.ml_drift_m_per_ns(td)
    if drift == "analytic":
        return _air.analytic_drift_m_per_ns(td)
    raise ValueError(f"drift: expected 'morrow_lowke', 'analytic' or a mu*N Table, got {drift!r}")


def _check_drift(where, drift):
    if isinstance(drift, Table):
        if drift.quantity not in ("mu*N", "Mobility *N (1/m/V/s)"):
            raise ValueError(f"{where}: drift table must hold mu*N (1/(m V s)), got "
                             f"{drift.quantity!r}")
    elif drift not in ("morrow_lowke", "analytic"):
        raise ValueError(f"{where}: drift must be 'morrow_lowke', 'analytic' or a mu*N Table, "
                         f"got {drift!r}")


@dataclass(frozen=True)
class TownsendTable(RateLaw):
    """Frequency nu = (alpha/N)(E/N) * N * |W_e| from a tabulated reduced Townsend coefficient
    (alpha/N or eta/N in m^2 vs Td) and the drift speed (a mu*N table, or "morrow_lowke" /
    "analytic" fits). Two-body scaling (alpha proportional to N) is assumed."""

    coefficient: Table
    drift: Union[str, Table] = "morrow_lowke"
    required_order = 1

    def check(self, where):
        if not isinstance(self.coefficient, Table):
            raise ValueError(f"{where}: coefficient must be a Table, got {self.coefficient!r}")
        _check_drift(where, self.drift)

    def scaled(self, cond, order):
        a = self.coefficient.evaluate(cond.td, scale=N_REF) * cond.n_rel  # 1/m
        return a * _drift_m_per_ns(self.drift, cond.td)


@dataclass(frozen=True)
class RateTable(RateLaw):
    """k = k_table(E/N) N^gas_order from a tabulated rate coefficient (BOLSIG+ style, m^3/s
    vs Td; gas_order 1 for an electron-neutral process)."""

    table: Table
    gas_order: int = 1

    def check(self, where):
        if not isinstance(self.table, Table):
            raise ValueError(f"{where}: table must be a Table, got {self.table!r}")
        _check_nonneg(where, gas_order=self.gas_order)

    def scaled(self, cond, order):
        c = N_REF**self.gas_order * _scale_factor(order)
        return self.table.evaluate(cond.td, scale=c) * _gas_power(cond.n_rel, self.gas_order)


N2_VIBRATIONAL_QUANTUM = 0.28887 * EV  # J; N2 X(v=0->1), 2329.9 cm^-1 (Huber & Herzberg 1979)


@dataclass(frozen=True)
class JouleFraction(RateLaw):
    """Vibrational quanta made per electron per second: g e E |W_e| / quantum_energy [1/s].

    The power one electron takes from the field is e E |W_e|; the fraction ``g`` goes to the
    vibrational reservoir (the paper's note on eq. 3), counted in quanta of ``quantum_energy``
    (J). Use as "e -> e + N2(v)"; its log-multiplier scales g.
    """

    g: float
    quantum_energy: float = N2_VIBRATIONAL_QUANTUM
    drift: Union[str, Table] = "morrow_lowke"
    required_order = 1

    def check(self, where):
        if not (0.0 <= self.g <= 1.0):
            raise ValueError(f"{where}: vibrational fraction g must be in [0, 1], got {self.g!r}")
        if not self.quantum_energy > 0:
            raise ValueError(f"{where}: quantum_energy must be > 0 J, got {self.quantum_energy!r}")
        _check_drift(where, self.drift)

    def scaled(self, cond, order):
        # e E W / eps * t0 with E = td 1e-21 N_REF n_rel (V/m) and W in m/ns
        c = self.g * ELEMENTARY_CHARGE * TOWNSEND * N_REF / self.quantum_energy
        return c * cond.td * cond.n_rel * _drift_m_per_ns(self.drift, cond.td)


@dataclass(frozen=True)
class MillikanWhite(RateLaw):
    """Vibration–translation relaxation frequency 1/tau_VT from Millikan & White (1963):

        p tau = exp(A (T^-1/3 - 0.015 mu^1/4) - 18.42)  [atm s],  A = 1.16e-3 mu^1/2 theta^4/3,

    p = N k_B T, mu the collision reduced mass (amu), theta the vibrational temperature (K).
    Defaults: N2–N2 (mu = 14, theta = 3393 K). Use as "N2(v) -> " (first order).
    """

    theta: float = 3393.0
    reduced_mass_amu: float = 14.0
    required_order = 1

    def check(self, where):
        if not (self.theta > 0 and self.reduced_mass_amu > 0):
            raise ValueError(f"{where}: theta and reduced_mass_amu must be > 0, got "
                             f"{self.theta!r}, {self.reduced_mass_amu!r}")

    def scaled(self, cond, order):
        mu = self.reduced_mass_amu
        A = 1.16e-3 * mu**0.5 * self.theta ** (4.0 / 3.0)
        T = cond.t_gas
        p_atm = cond.n_rel * T * (N_REF * K_BOLTZMANN / 101325.0)
        log_ptau = A * (T ** (-1.0 / 3.0) - 0.015 * mu**0.25) - 18.42
        return p_atm * jnp.exp(-log_ptau) * TIME_UNIT


# --- reactions -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Reaction:
    """reactants -> products with a rate law. Names may repeat (stoichiometric count).

    ``allow_charge_change=True`` lets a reaction change the tracked charge (an effective,
    non-conserving source); otherwise building a Mechanism with it raises ValueError.
    """

    reactants: tuple
    products: tuple
    rate: RateLaw
    name: str
    allow_charge_change: bool = False

    def __post_init__(self):
        object.__setattr__(self, "reactants", tuple(self.reactants))
        object.__setattr__(self, "products", tuple(self.products))
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"Reaction name: expected a non-empty string, got {self.name!r}")
        if not isinstance(self.rate, RateLaw):
            raise ValueError(f"reaction {self.name!r}: rate must be a RateLaw, got {self.rate!r}")

    @property
    def equation(self) -> str:
        def side(xs):
            return " + ".join(xs) if xs else "(nothing)"
        return f"{side(self.reactants)} -> {side(self.products)}"


_TERM = re.compile(r"^\s*(\d+)?\s*([^\s]+)\s*$")


def _parse_side(text: str, where: str) -> tuple:
    text = text.strip()
    if text in ("", "0", "∅", "(nothing)"):
        return ()
    out = []
    for term in re.split(r"\s\+\s", f" {text} "):
        term = term.strip()
        if not term:
            continue
        m = _TERM.match(term)
        if not m:
            raise ValueError(f"{where}: cannot parse term {term!r}")
        out += [m.group(2)] * int(m.group(1) or 1)
    return tuple(out)


def reaction(equation: str, rate: RateLaw, name: str, *, allow_charge_change: bool = False) -> Reaction:
    """Build a Reaction from text, e.g. ``reaction("e + M+ -> ", Constant(2e-13), "recomb")``.
    Terms are separated by " + " (spaces required, so "M+" is a name); "2 e" counts twice."""
    if "->" not in equation:
        raise ValueError(f"reaction {name!r}: equation {equation!r} has no '->'")
    lhs, rhs = equation.split("->", 1)
    where = f"reaction {name!r}"
    return Reaction(_parse_side(lhs, where), _parse_side(rhs, where), rate, name,
                    allow_charge_change)


# --- mechanism -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Mechanism:
    """Species and reactions (static, hashable). Validated when built; see module docstring.

    ``background`` names may appear in reactions and are not tracked (their density is inside
    the rate law). Species order is the order of the density columns (S,).
    """

    species: tuple
    reactions: tuple
    name: str = "custom"
    background: tuple = BACKGROUND

    def __post_init__(self):
        object.__setattr__(self, "species", tuple(self.species))
        object.__setattr__(self, "reactions", tuple(self.reactions))
        object.__setattr__(self, "background", tuple(self.background))
        names = [s.name for s in self.species]
        for s in self.species:
            if not isinstance(s, Species):
                raise ValueError(f"mechanism {self.name!r}: species entries must be Species, "
                                 f"got {s!r}")
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ValueError(f"mechanism {self.name!r}: duplicate species {sorted(dup)}")
        clash = set(names) & set(self.background)
        if clash:
            raise ValueError(f"mechanism {self.name!r}: species {sorted(clash)} are also "
                             f"background-gas names {self.background}")
        rnames = [r.name for r in self.reactions]
        dup = {n for n in rnames if rnames.count(n) > 1}
        if dup:
            raise ValueError(f"mechanism {self.name!r}: duplicate reaction names {sorted(dup)}")
        z = {s.name: int(s.charge_number) for s in self.species}
        for r in self.reactions:
            if not isinstance(r, Reaction):
                raise ValueError(f"mechanism {self.name!r}: reactions must be Reaction, got {r!r}")
            where = f"reaction {r.name!r} ({r.equation})"
            for nm in r.reactants + r.products:
                if nm not in z and nm not in self.background:
                    raise ValueError(f"{where}: unknown species {nm!r}{_nearest(nm, z)}; "
                                     f"known species {list(z)}, background {list(self.background)}")
            order = sum(1 for nm in r.reactants if nm in z)
            if r.rate.required_order is not None and order != r.rate.required_order:
                raise ValueError(f"{where}: rate law {type(r.rate).__name__} needs "
                                 f"{r.rate.required_order} tracked reactant(s), the reaction has "
                                 f"{order}")
            r.rate.check(where)
            dq = sum(z.get(nm, 0) for nm in r.products) - sum(z.get(nm, 0) for nm in r.reactants)
            if dq != 0 and not r.allow_charge_change:
                raise ValueError(f"{where}: does not conserve charge (products - reactants = "
                                 f"{dq:+d} e); pass allow_charge_change=True if intended")

    # ---- static structure ----
    @property
    def species_names(self) -> tuple:
        return tuple(s.name for s in self.species)

    @property
    def reaction_names(self) -> tuple:
        return tuple(r.name for r in self.reactions)

    @property
    def n_species(self) -> int:
        return len(self.species)

    @property
    def n_reactions(self) -> int:
        return len(self.reactions)

    @cached_property
    def charge_numbers(self) -> np.ndarray:
        """(S,) int charge numbers z_s."""
        return np.array([int(s.charge_number) for s in self.species], dtype=int)

    @cached_property
    def masses(self) -> np.ndarray:
        return np.array([s.mass for s in self.species], dtype=float)

    @cached_property
    def signed(self) -> np.ndarray:
        """(S,) bool: True for signed species (never clipped, may be negative)."""
        return np.array([bool(s.signed) for s in self.species], dtype=bool)

    def index(self, name: str) -> int:
        try:
            return self.species_names.index(name)
        except ValueError:
            raise ValueError(f"mechanism {self.name!r}: no species {name!r}"
                             f"{_nearest(name, self.species_names)}; has {self.species_names}") from None

    @cached_property
    def reactant_indices(self) -> tuple:
        """Per reaction, the tuple of tracked reactant indices (with multiplicity)."""
        idx = {n: i for i, n in enumerate(self.species_names)}
        return tuple(tuple(idx[nm] for nm in r.reactants if nm in idx) for r in self.reactions)

    @cached_property
    def orders(self) -> tuple:
        return tuple(len(ix) for ix in self.reactant_indices)

    @cached_property
    def stoichiometry(self) -> np.ndarray:
        """(S, R) net stoichiometric matrix nu_sj (products - reactants)."""
        idx = {n: i for i, n in enumerate(self.species_names)}
        nu = np.zeros((self.n_species, self.n_reactions), dtype=float)
        for j, r in enumerate(self.reactions):
            for nm in r.reactants:
                if nm in idx:
                    nu[idx[nm], j] -= 1
            for nm in r.products:
                if nm in idx:
                    nu[idx[nm], j] += 1
        return nu

    @cached_property
    def implicit_mask(self) -> np.ndarray:
        """(R,) bool: reactions that consume at least one tracked reactant (net). These are the
        stiff losses; the others (pure production or growth, e.g. e -> 2 e + M+) are non-stiff.
        Used by the IMEX (KenCarp) split and the Rosenbrock-W Jacobian."""
        nu = self.stoichiometry
        return np.array([any(nu[i, j] < 0 for i in set(ix)) for j, ix in
                         enumerate(self.reactant_indices)], dtype=bool)

    @cached_property
    def charge_conserving(self) -> bool:
        return bool(np.all(self.charge_numbers @ self.stoichiometry == 0))

    # ---- parameters ----
    def default_params(self) -> dict:
        """{reaction name: 0.0} log-multipliers (k_j -> k_j exp(m_j))."""
        return {r.name: jnp.asarray(0.0) for r in self.reactions}

    def log_multipliers(self, params, dtype=None):
        """(..., R) log-multipliers from params: None, a {name: value} dict (values () or
        broadcastable batch shapes) or an array with last axis R."""
        dtype = dtype or jnp.result_type(float)
        R = self.n_reactions
        if params is None:
            return jnp.zeros((R,), dtype)
        if isinstance(params, dict):
            names = self.reaction_names
            extra = [k for k in params if k not in names]
            if extra:
                k = extra[0]
                raise ValueError(f"params: unknown reaction {k!r}{_nearest(k, names)} for "
                                 f"mechanism {self.name!r}; reactions are {list(names)}")
            missing = [n for n in names if n not in params]
            if missing:
                raise ValueError(f"params: missing log-multipliers for {missing} (mechanism "
                                 f"{self.name!r}); start from mechanism.default_params()")
            if R == 0:
                return jnp.zeros((0,), dtype)
            vals = [jnp.asarray(params[n], dtype) for n in names]
            shape = jnp.broadcast_shapes(*[v.shape for v in vals])
            return jnp.stack([jnp.broadcast_to(v, shape) for v in vals], axis=-1)
        arr = jnp.asarray(params, dtype)
        if arr.ndim == 0 or arr.shape[-1] != R:
            raise ValueError(f"params: expected a dict of {R} log-multipliers or an array with "
                             f"last axis {R}, got shape {arr.shape}")
        return arr

    # ---- rates in internal units (used by the integrators) ----
    def scaled_coefficients(self, cond: Conditions, logm: Float[ArrayLike, "*#batch reactions"]
                            ) -> Float[Array, "*batch reactions"]:
        """(..., R) scaled rate coefficients k'_j exp(m_j)."""
        if self.n_reactions == 0:
            return jnp.zeros(jnp.shape(cond.td) + (0,), jnp.result_type(cond.td, float))
        ks = [r.rate.scaled(cond, q) for r, q in zip(self.reactions, self.orders)]
        shape = jnp.broadcast_shapes(jnp.shape(cond.td), *[jnp.shape(k) for k in ks])
        k = jnp.stack([jnp.broadcast_to(kk, shape) for kk in ks], axis=-1)
        return k * jnp.exp(logm)

    def scaled_rates(self, y: Float[Array, "*batch species"], k: Float[Array, "*batch reactions"]
                     ) -> Float[Array, "*batch reactions"]:
        """(..., R) reaction rates r_j = k_j prod n_s in internal units; y (..., S), k (..., R)."""
        if self.n_reactions == 0:
            return jnp.zeros(y.shape[:-1] + (0,), y.dtype)
        cols = []
        for j, ix in enumerate(self.reactant_indices):
            r = k[..., j]
            for i in ix:
                r = r * y[..., i]
            cols.append(r)
        return jnp.stack(cols, axis=-1)

    def scaled_rate_jacobian(self, y: Float[Array, "*batch species"], k: Float[Array, "*batch reactions"]
                             ) -> Float[Array, "*batch reactions species"]:
        """(..., R, S) d r_j / d n_s of the mass-action rates, written out (no autodiff: the
        fast integrators use it inside their substeps, where it keeps compiles and reverse
        mode cheap): sum over the positions p of s among the reactants of k_j prod_{q != p}."""
        S, R = self.n_species, self.n_reactions
        zero = jnp.zeros(y.shape[:-1], y.dtype)
        rows = []
        for j, ix in enumerate(self.reactant_indices):
            cols = [zero] * S
            for p, sp in enumerate(ix):
                term = k[..., j]
                for q, sq in enumerate(ix):
                    if q != p:
                        term = term * y[..., sq]
                cols[sp] = cols[sp] + term
            rows.append(jnp.stack(cols, axis=-1))
        if not rows:
            return jnp.zeros(y.shape[:-1] + (0, S), y.dtype)
        return jnp.stack(rows, axis=-2)

    def scaled_rhs(self, y: Float[Array, "*batch species"], k: Float[Array, "*batch reactions"],
                   mask: Optional[Bool[ArrayLike, " reactions"]] = None) -> Float[Array, "*batch species"]:
        """(..., S) dn/dt in internal units; ``mask`` (R,) bool keeps only those reactions."""
        r = self.scaled_rates(y, k)
        nu = self.stoichiometry if mask is None else self.stoichiometry * np.asarray(mask)[None]
        return r @ jnp.asarray(nu.T, y.dtype)

    # ---- SI public API ----
    def _prep(self, densities, E_abs, N_gas, T_gas, T_e, params):
        n = jnp.asarray(densities)
        dtype = jnp.result_type(n, float)
        if n.shape[-1:] != (self.n_species,):
            raise ValueError(f"densities: expected last axis {self.n_species} (species "
                             f"{self.species_names}), got shape {n.shape}")
        cond = make_conditions(jnp.asarray(E_abs, dtype), jnp.asarray(N_gas, dtype),
                               jnp.asarray(T_gas, dtype), None if T_e is None else jnp.asarray(T_e, dtype))
        k = self.scaled_coefficients(cond, self.log_multipliers(params, dtype))
        return n.astype(dtype) / DENSITY_UNIT, k

    def rate_coefficients(self, E_abs: Float[ArrayLike, "*batch"], N_gas: Float[ArrayLike, "*batch"], T_gas: Float[ArrayLike, "*batch"], T_e: Optional[Float[ArrayLike, "*batch"]] = None,
                          params=None) -> Float[Array, "*batch reactions"]:
        """(..., R) SI rate coefficients k_j exp(m_j) [m^{3(q-1)}/s]. Three-body values
        underflow float32: use float64 here (the integrators never form these)."""
        dtype = jnp.result_type(jnp.asarray(E_abs), float)
        cond = make_conditions(jnp.asarray(E_abs, dtype), jnp.asarray(N_gas, dtype),
                               jnp.asarray(T_gas, dtype), None if T_e is None else jnp.asarray(T_e, dtype))
        k = self.scaled_coefficients(cond, self.log_multipliers(params, dtype))
        conv = np.array([1.0 / _scale_factor(q) for q in self.orders], dtype=float)
        return k * jnp.asarray(conv, dtype)

    def reaction_rates(self, densities: Float[ArrayLike, "*batch species"], E_abs: Float[ArrayLike, "*batch"], N_gas: Float[ArrayLike, "*batch"], T_gas: Float[ArrayLike, "*batch"],
                       T_e: Optional[Float[ArrayLike, "*batch"]] = None, params=None) -> Float[Array, "*batch reactions"]:
        """(..., R) SI reaction rates r_j [m^-3 s^-1] (per particle: vmappable)."""
        y, k = self._prep(densities, E_abs, N_gas, T_gas, T_e, params)
        return self.scaled_rates(y, k) * (DENSITY_UNIT / TIME_UNIT)

    def source(self, densities: Float[ArrayLike, "*batch species"], E_abs: Float[ArrayLike, "*batch"], N_gas: Float[ArrayLike, "*batch"], T_gas: Float[ArrayLike, "*batch"], T_e: Optional[Float[ArrayLike, "*batch"]] = None,
               params=None) -> Float[Array, "*batch species"]:
        """(..., S) dn/dt [m^-3 s^-1] at densities (..., S) m^-3, |E| V/m, N m^-3, T K."""
        y, k = self._prep(densities, E_abs, N_gas, T_gas, T_e, params)
        return self.scaled_rhs(y, k) * (DENSITY_UNIT / TIME_UNIT)

    def charge_source(self, densities: Float[ArrayLike, "*batch species"], E_abs: Float[ArrayLike, "*batch"], N_gas: Float[ArrayLike, "*batch"], T_gas: Float[ArrayLike, "*batch"],
                      T_e: Optional[Float[ArrayLike, "*batch"]] = None, params=None) -> Float[Array, "*batch"]:
        """(...,) sum_s z_s dn_s/dt [elementary charges m^-3 s^-1]: 0 for charge-conserving
        mechanisms (identically, by construction); the net-charge source otherwise."""
        s = self.source(densities, E_abs, N_gas, T_gas, T_e, params)
        return s @ jnp.asarray(self.charge_numbers, s.dtype)

    # ---- building ----
    def restrict(self, species_names: Sequence[str]) -> "Mechanism":
        """The mechanism for a scene that has only ``species_names`` (in that order): keeps only
        the reactions whose tracked reactants and products are all among them."""
        species_names = tuple(species_names)
        for nm in species_names:
            self.index(nm)
        if len(set(species_names)) != len(species_names):
            raise ValueError(f"species_names: duplicates in {species_names}")
        keep = set(species_names)
        sp = tuple(self.species[self.index(nm)] for nm in species_names)
        tracked = set(self.species_names)
        rx = tuple(r for r in self.reactions
                   if all(nm in keep for nm in r.reactants + r.products if nm in tracked))
        return Mechanism(sp, rx, name=f"{self.name}[{','.join(species_names)}]",
                         background=self.background)

    def extend(self, species: Sequence[Species] = (), reactions: Sequence[Reaction] = (),
               name: Optional[str] = None) -> "Mechanism":
        """A new mechanism with extra species and reactions appended."""
        return Mechanism(self.species + tuple(species), self.reactions + tuple(reactions),
                         name=name or self.name, background=self.background)

    def describe(self) -> str:
        """Human-readable listing of species and reactions."""
        out = [f"mechanism {self.name!r}: {self.n_species} species, {self.n_reactions} reactions"]
        for s in self.species:
            out.append(f"  species {s.name:8s} z={s.charge_number:+d} m={s.mass:.4g} kg"
                       + (" signed" if s.signed else ""))
        for r, imp in zip(self.reactions, self.implicit_mask):
            out.append(f"  {r.name:16s} {r.equation:28s} {type(r.rate).__name__}"
                       + ("" if imp else "  [non-stiff]"))
        return "\n".join(out)


ELECTRON = Species("e", -1, ELECTRON_MASS)
