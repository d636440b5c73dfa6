"""Physics of the single-rod electrohydraulic cylinder: pure models and an integrator (no I/O)."""

from plant_emulator import jit as _jit  # noqa: F401  (numba's cache directory, before any @njit)
from plant_emulator.errors import HilError, InvalidInput, ParameterError
from plant_emulator.integrator import DEFAULT_MAX_STEP_S, IntegratorSettings, advance, rk4_step
from plant_emulator.model import MODELS, PHYSICAL, POWER_TERMS, REDUCED, PlantModel, derivatives
from plant_emulator.params import BAR, LPM, NO_DISTURBANCE, DisturbanceParams, PlantParams

__all__ = [
    "BAR",
    "DEFAULT_MAX_STEP_S",
    "LPM",
    "MODELS",
    "NO_DISTURBANCE",
    "PHYSICAL",
    "POWER_TERMS",
    "REDUCED",
    "DisturbanceParams",
    "HilError",
    "IntegratorSettings",
    "InvalidInput",
    "ParameterError",
    "PlantModel",
    "PlantParams",
    "advance",
    "derivatives",
    "rk4_step",
]
