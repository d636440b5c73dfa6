"""Variable supply pressure law (paper eqs 12-17): the supply pressure the trajectory needs.

The PDV is assumed to run at a nominal opening u1n (5 V, half of u1max): the desired chamber
pressures follow from the orifice equations at that opening and the force balance along the
trajectory, with the NDO's d1 estimate as the load (a force m*d1), plus a margin pm for what the
model does not know.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from plant_emulator.errors import ParameterError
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
    a1, a2, m, b = p.area_piston_m2, p.area_rod_side_m2, p.mass_kg, p.damping_nspm
    pr = p.tank_pressure_pa
    if not s.use_load_estimate:
        d1_mps2 = 0.0
    q = yd1_mps * yd1_mps / (p.valve_gain**2 * s.nominal_u1_v**2)
    if yd1_mps >= 0.0:
        p2d = a2 * a2 * q + pr
        p1d = (p2d * a2 + m * yd2_mps2 + b * yd1_mps - m * d1_mps2) / a1
        return p1d + a1 * a1 * q + s.margin_pa
    p1d = a1 * a1 * q + pr
    p2d = (p1d * a1 - m * yd2_mps2 - b * yd1_mps + m * d1_mps2) / a2
    return p2d + a2 * a2 * q + s.margin_pa
