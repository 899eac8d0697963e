"""Built-in mechanisms: ``get_mechanism(name, **options)``.

- ``air_morrow_lowke``: e, M+ (lumped positive ion), M- (lumped negative ion, O2-):
      ionization     e -> 2 e + M+        alpha |W_e|            (Morrow & Lowke 1997)
      attachment2    e + O2 -> M-         eta2 |W_e|             (Morrow & Lowke 1997)
      attachment3    e + O2 + M -> M- + M eta3 |W_e|             (Morrow & Lowke 1997)
      recombination_ei  e + M+ ->         2e-7 cm^3/s            (Morrow & Lowke 1997)
      recombination_ii  M+ + M- ->        2e-7 cm^3/s            (Morrow & Lowke 1997)
      detachment     M- + M -> e + M      1.24e-17 exp(-(179/(8.8 + E/N[Td]))^2) m^3/s * N
                                          (O2- + M; Pancheshnyi 2013, as in docs/physics/air.md section 3)
- ``air_analytic``: e, M+, M- with ionisation alpha mu E and attachment eta mu E of the analytic
  model (Bagheri et al. 2018); ions immobile, no recombination or detachment.
- ``air_tabulated``: air_morrow_lowke with ionisation and (total) attachment read from a table
  file (default: the packaged afivo-format table generated from the Morrow–Lowke fits).
- ``net_charge``: the paper's one-species model. One signed species "net" whose density is
  q/e = n+ - n- - n_e (elementary charges per m^3). Charge-conserving chemistry changes none of
  it: the net source sum_s z_s S_s of any charge-conserving mechanism is identically 0
  (``Mechanism.charge_source``), so this mechanism has *no* reactions and a scene that uses
  it compiles no chemistry at all. What moves net charge between model particles is transport
  (the different drift of the carriers), not chemistry. A scene that wants an effective,
  net-charge-changing closure (e.g. a source standing for carriers that leave the particle
  faster than it moves) adds it explicitly: ``get_mechanism("net_charge", reactions=[...])``
  with ``allow_charge_change=True`` on each such reaction.
- ``air_morrow_lowke_vib``: air_morrow_lowke plus the vibrational reservoir N2(v)
  (``with_vibrational_reservoir``).

Every built-in takes ``reactions=`` (extra Reaction objects) and returns a validated Mechanism.
"""

from __future__ import annotations

import os
from typing import Optional, Sequence

from ..units import AMU, ELECTRON_MASS
from . import air as _air
from .mechanism import (
    AnalyticAir,
    Constant,
    FieldExponential,
    JouleFraction,
    Mechanism,
    MillikanWhite,
    MorrowLowke,
    N2_VIBRATIONAL_QUANTUM,
    Reaction,
    Species,
    TownsendTable,
)
from .tables import read_afivo_table

ELECTRON = Species("e", -1, ELECTRON_MASS)
POSITIVE_ION = Species("M+", +1, 28.85 * AMU)  # lumped N2+/O2+ (dry-air mean molecular mass)
NEGATIVE_ION = Species("M-", -1, 32.0 * AMU)  # O2-
NET_CHARGE = Species("net", +1, 28.85 * AMU, signed=True)
N2_VIB = Species("N2(v)", 0, 28.0 * AMU, energy=N2_VIBRATIONAL_QUANTUM)

DATA_DIR = os.path.join(os.path.dirname(os.path.dirname(__file__)), "data")
AIR_TABLE_AFIVO = os.path.join(DATA_DIR, "air_morrow_lowke_afivo.txt")


def _recombination_and_detachment():
    return (
        Reaction(("e", "M+"), (), Constant(_air.BETA_ELECTRON_ION), "recombination_ei"),
        Reaction(("M+", "M-"), (), Constant(_air.BETA_ION_ION), "recombination_ii"),
        Reaction(("M-", "M"), ("e", "M"), FieldExponential(1.24e-17, 179.0, 8.8, gas_order=1),
                 "detachment"),
    )


def air_morrow_lowke(reactions: Sequence[Reaction] = ()) -> Mechanism:
    """Morrow–Lowke dry air: e, M+, M-; see the module docstring for the reactions."""
    rx = (
        Reaction(("e", "M"), ("e", "e", "M+", "M"), MorrowLowke("ionization"), "ionization"),
        Reaction(("e", "O2"), ("M-",), MorrowLowke("attachment2"), "attachment2"),
        Reaction(("e", "O2", "M"), ("M-", "M"), MorrowLowke("attachment3"), "attachment3"),
    ) + _recombination_and_detachment()
    return Mechanism((ELECTRON, POSITIVE_ION, NEGATIVE_ION), rx + tuple(reactions),
                     name="air_morrow_lowke")


def air_analytic(reactions: Sequence[Reaction] = ()) -> Mechanism:
    """Analytic air model (Bagheri et al. 2018): ionisation and attachment only."""
    rx = (
        Reaction(("e", "M"), ("e", "e", "M+", "M"), AnalyticAir("ionization"), "ionization"),
        Reaction(("e", "O2"), ("M-",), AnalyticAir("attachment"), "attachment"),
    )
    return Mechanism((ELECTRON, POSITIVE_ION, NEGATIVE_ION), rx + tuple(reactions),
                     name="air_analytic")


def air_tabulated(path: Optional[str] = None, *, gas_number_density: float = _air.N0_MORROW_LOWKE,
                  reactions: Sequence[Reaction] = ()) -> Mechanism:
    """Air with ionisation/attachment from an afivo-format table file (blocks
    efield[V/m]_vs_alpha[1/m], efield[V/m]_vs_eta[1/m], efield[V/m]_vs_mu[m2/Vs]) at the
    table's ``gas_number_density``; recombination and detachment as air_morrow_lowke. The
    tabulated eta is the total attachment at that density (its three-body part then scales as
    N, not N^2, away from it)."""
    path = path or AIR_TABLE_AFIVO
    alpha = read_afivo_table(path, "efield[V/m]_vs_alpha[1/m]", gas_number_density=gas_number_density)
    eta = read_afivo_table(path, "efield[V/m]_vs_eta[1/m]", gas_number_density=gas_number_density)
    mob = read_afivo_table(path, "efield[V/m]_vs_mu[m2/Vs]", gas_number_density=gas_number_density)
    rx = (
        Reaction(("e", "M"), ("e", "e", "M+", "M"), TownsendTable(alpha, mob), "ionization"),
        Reaction(("e", "O2"), ("M-",), TownsendTable(eta, mob), "attachment"),
    ) + _recombination_and_detachment()
    return Mechanism((ELECTRON, POSITIVE_ION, NEGATIVE_ION), rx + tuple(reactions),
                     name="air_tabulated")


def net_charge(reactions: Sequence[Reaction] = ()) -> Mechanism:
    """The paper's one-species model: signed species "net" (q/e = n+ - n- - n_e per m^3) and
    no reactions unless effective ones are passed (see the module docstring)."""
    return Mechanism((NET_CHARGE,), tuple(reactions), name="net_charge")


def with_vibrational_reservoir(mechanism: Mechanism, *, g: float = 0.5, carrier: str = "e",
                               relaxation=None, quantum_energy: float = N2_VIBRATIONAL_QUANTUM,
                               drift: str = "morrow_lowke") -> Mechanism:
    """Add the vibrational reservoir N2(v) (counted in quanta of ``quantum_energy``):

        vib_excitation  carrier -> carrier + N2(v)   g e E |W_e| / quantum_energy   [1/s]
        vib_relaxation  N2(v) ->                     1 / tau_VT (Millikan–White N2–N2)

    so the vibrational energy density is eps_v = quantum_energy n_{N2(v)} and, at fixed E,
    eps_v(t) = g P tau (1 - exp(-t/tau)) + eps_v(0) exp(-t/tau) with P = e E |W_e| n_e. The heat
    released is quantum_energy times the vib_relaxation amount (``integrate(...,
    return_amounts=True)``). ``g`` is a model input (no default from data: 0.5 is a
    placeholder a scene should set); its log-multiplier makes it differentiable.
    """
    vib = Species(N2_VIB.name, 0, N2_VIB.mass, energy=quantum_energy)
    rx = (
        Reaction((carrier,), (carrier, vib.name), JouleFraction(g, quantum_energy, drift),
                 "vib_excitation"),
        Reaction((vib.name,), (), relaxation or MillikanWhite(), "vib_relaxation"),
    )
    return mechanism.extend((vib,), rx, name=f"{mechanism.name}_vib")


_BUILTINS = {
    "air_morrow_lowke": air_morrow_lowke,
    "air_analytic": air_analytic,
    "air_tabulated": air_tabulated,
    "net_charge": net_charge,
    "air_morrow_lowke_vib": lambda **kw: with_vibrational_reservoir(
        air_morrow_lowke(kw.pop("reactions", ())), **kw),
}


def available_mechanisms() -> tuple:
    return tuple(_BUILTINS)


def get_mechanism(name: str, **options) -> Mechanism:
    """A built-in mechanism by name (``available_mechanisms()``), with its options."""
    if name not in _BUILTINS:
        import difflib

        m = difflib.get_close_matches(name, list(_BUILTINS), n=1)
        hint = f" (did you mean {m[0]!r}?)" if m else ""
        raise ValueError(f"mechanism: unknown name {name!r}{hint}; known: {list(_BUILTINS)}")
    return _BUILTINS[name](**options)
