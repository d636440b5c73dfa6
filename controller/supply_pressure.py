"""Variable supply pressure law (paper eqs 12-17): the supply pressure the trajectory needs.

The PDV is assumed to run at a nominal opening u1n (5 V, half of u1max): the desired chamber
pressures follow from the orifice equations at that opening and the force balance along the
trajectory, with the NDO's d1 estimate as the load (a force m*d1), plus a margin pm for what the
model does not know. The law itself is compiled in :mod:`controller.kernels`; this is its API.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from controller import kernels
from plant_emulator.errors import ParameterError
from plant_emulator.hydraulics import params_array
from plant_emulator.params import BAR, PlantParams


@dataclass(frozen=True)
class SupplyPressureParams:
    """Fixed supply (PID, SMC, OFC, OFDC) and the variable law's settings (OFDESC)."""

    fixed_pressure_pa: float = 50.0 * BAR
    nominal_u1_v: float = 5.0
    margin_pa: float = 10.0 * BAR
    # Feed the NDO's d1 estimate into the law (the paper). From position alone d1_hat is not the
    # load but the unobservable share of x3 + d1, and on the physical plant it absorbs the model's
    # eq 8 error (it swings +-12 m/s^2 against a true +-2): False drops it from the law.
    use_load_estimate: bool = True
    # The PRV command never moves faster than this (a pressure step is a hydraulic shock);
    # 1e9 Pa/s = 10 bar per millisecond. It only binds at the start, where OFDESC leaves 50 bar.
    max_rate_pa_per_s: float = 1.0e9

    def __post_init__(self) -> None:
        for name in ("fixed_pressure_pa", "nominal_u1_v", "margin_pa", "max_rate_pa_per_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ParameterError(f"SupplyPressureParams.{name} must be finite and >= 0: {v!r}")
        if self.nominal_u1_v == 0.0:
            raise ParameterError("SupplyPressureParams.nominal_u1_v must be > 0")


def variable_supply_pressure(
    p: PlantParams, s: SupplyPressureParams, yd1_mps: float, yd2_mps2: float, d1_mps2: float
) -> float:
    """Desired supply pressure psd (Pa), eqs 16 (forward, yd' >= 0) and 17 (backward)."""
    return float(
        kernels.variable_supply_pressure(
            params_array(p),
            s.nominal_u1_v,
            s.margin_pa,
            s.use_load_estimate,
            float(yd1_mps),
            float(yd2_mps2),
            float(d1_mps2),
        )
    )
