"""The controller's model of the plant: g1, g2, g3 and phi2 of the paper's eqs 10-11.

Pure functions of the estimated state; the controller's nominal parameters are a
:class:`~plant_emulator.params.PlantParams` instance (it may differ from the emulated plant's).
"""

from __future__ import annotations

import math

from plant_emulator.model import g_functions
from plant_emulator.params import PlantParams

#: Floor on the orifice pressure drop inside g1 (Pa). g1 -> 0 when the estimated load pressure
#: approaches the supply, and u1 = (...)/g1 would blow up; the floor bounds the model gain's
#: inverse (u1 saturates anyway).
G1_DROP_FLOOR_PA = 0.5e5


def g1_gains(p: PlantParams, y_m: float, x3_mps2: float, ps_pa: float) -> tuple[float, float]:
    """(g1 for u1 >= 0, g1 for u1 < 0), paper eq 11, with the drop floored at 0.5 bar."""
    n = p.area_ratio
    p_load = p.mass_kg * x3_mps2 / p.area_piston_m2
    common = p.valve_gain * p.bulk_modulus_pa / p.mass_kg * g_functions(y_m, p)[0]
    drop_fwd = max((ps_pa - p_load) / (1.0 + n), G1_DROP_FLOOR_PA)
    drop_bwd = max((n * ps_pa + p_load) / (1.0 + n), G1_DROP_FLOOR_PA)
    return common * math.sqrt(drop_fwd), common * math.sqrt(drop_bwd)


def g2_g3(p: PlantParams, y_m: float) -> tuple[float, float]:
    """(g2, g3) of eq 11."""
    ga, gb = g_functions(y_m, p)
    return (
        p.bulk_modulus_pa / p.mass_kg * gb,
        p.bulk_modulus_pa * p.leakage_m5_per_ns / p.mass_kg * ga,
    )


def phi2(p: PlantParams, y_m: float, x2_mps: float, x3_mps2: float, ps_pa: float) -> float:
    """phi2 = -g2 x2 - 2 m g3 x3/((1+n) A1) - (n-1) ps g3/(1+n) (the paper's /A1 typo removed)."""
    g2, g3 = g2_g3(p, y_m)
    n = p.area_ratio
    return (
        -g2 * x2_mps
        - 2.0 * p.mass_kg * g3 * x3_mps2 / ((1.0 + n) * p.area_piston_m2)
        - (n - 1.0) * ps_pa * g3 / (1.0 + n)
    )
