"""The controller's model of the plant: g1, g2, g3 and phi2 of the paper's eqs 10-11.

Typed API over :mod:`controller.kernels` (compiled, the one implementation); the controller's
nominal parameters are a :class:`~plant_emulator.params.PlantParams` instance (it may differ
from the emulated plant's).
"""

from __future__ import annotations

from controller import kernels
from controller.kernels import G1_DROP_FLOOR_PA
from plant_emulator.hydraulics import params_array
from plant_emulator.params import PlantParams

__all__ = ["G1_DROP_FLOOR_PA", "g1_gains", "g2_g3", "phi2"]


def g1_gains(p: PlantParams, y_m: float, x3_mps2: float, ps_pa: float) -> tuple[float, float]:
    """(g1 for u1 >= 0, g1 for u1 < 0), paper eq 11, with the drop floored at 0.5 bar."""
    a, b = kernels.g1_gains(params_array(p), float(y_m), float(x3_mps2), float(ps_pa))
    return float(a), float(b)


def g2_g3(p: PlantParams, y_m: float) -> tuple[float, float]:
    """(g2, g3) of eq 11."""
    a, b = kernels.g2_g3(params_array(p), float(y_m))
    return float(a), float(b)


def phi2(p: PlantParams, y_m: float, x2_mps: float, x3_mps2: float, ps_pa: float) -> float:
    """phi2 = -g2 x2 - 2 m g3 x3/((1+n) A1) - (n-1) ps g3/(1+n) (the paper's /A1 typo removed)."""
    return float(
        kernels.phi2(params_array(p), float(y_m), float(x2_mps), float(x3_mps2), float(ps_pa))
    )
