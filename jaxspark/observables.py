"""Units of the observables the run driver records (``jaxspark.run``): name -> SI unit string."""

from __future__ import annotations

__all__ = ["OBSERVABLE_UNITS"]

OBSERVABLE_UNITS = {
    "time": "s", "step": "", "dt": "s", "limiter": "", "limiter_counts": "", "charge": "C", "counts": "",
    "net_charge": "C", "power": "W", "joule_power": "W", "collisional_loss": "W",
    "mean_velocity": "m/s", "n_alive": "", "kinetic": "J", "thermal": "J", "vibrational": "J",
    "ledger_work": "J", "ledger_joule": "J", "ledger_loss": "J", "ledger_pressure_work": "J",
    "ledger_count_energy": "J", "ledger_smoothing_energy": "J", "ledger_outflow_energy": "J",
    "outflow_charge": "C", "chemistry_counts": "", "spawned": "", "ledger_residual": "J", "ledger_scale": "J",
    "electrode_charge": "C", "electrode_current": "A", "induced_charge": "C", "induced_current": "A",
}
