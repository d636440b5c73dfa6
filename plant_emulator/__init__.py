"""Physics of the single-rod electrohydraulic cylinder: pure models and an integrator (no I/O).

The names below are imported lazily (PEP 562): ``import plant_emulator.errors`` or
``plant_emulator.params`` (as the controller application does, for the shared hydraulic
relations and its nominal parameters) must not load the plant's dynamics and integrator.
"""

from typing import TYPE_CHECKING, Any

from plant_emulator import jit as _jit  # noqa: F401  (numba's cache directory, before any @njit)

if TYPE_CHECKING:
    from plant_emulator.errors import HilError, InvalidInput, ParameterError
    from plant_emulator.integrator import DEFAULT_MAX_STEP_S, IntegratorSettings, advance, rk4_step
    from plant_emulator.model import (
        MODELS,
        PHYSICAL,
        POWER_TERMS,
        REDUCED,
        PlantModel,
        derivatives,
    )
    from plant_emulator.params import BAR, LPM, NO_DISTURBANCE, DisturbanceParams, PlantParams

_WHERE = {
    **dict.fromkeys(("HilError", "InvalidInput", "ParameterError"), "errors"),
    **dict.fromkeys(
        ("DEFAULT_MAX_STEP_S", "IntegratorSettings", "advance", "rk4_step"), "integrator"
    ),
    **dict.fromkeys(
        ("MODELS", "PHYSICAL", "POWER_TERMS", "REDUCED", "PlantModel", "derivatives"), "model"
    ),
    **dict.fromkeys(("BAR", "LPM", "NO_DISTURBANCE", "DisturbanceParams", "PlantParams"), "params"),
}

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


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'plant_emulator' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(f"plant_emulator.{module}"), name)
