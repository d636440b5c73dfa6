"""Fixed-step RK4 with sub-steps and zero-order-hold input. No I/O, no clock.

The plant is advanced over one controller sample (or any interval) in ``n`` equal sub-steps no
longer than ``max_step_s``. The power terms returned by the right-hand side are integrated with
the same RK4 weights, i.e. as extra states of the augmented system, so energy integrals are as
accurate as the state itself.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from plant_emulator.errors import ParameterError
from plant_emulator.model import Input, PlantModel, State
from plant_emulator.params import PlantParams

#: Default integrator step: 1e-4 s, ten RK4 sub-steps per 1 ms sample. On the paper's scenario
#: halving it changes max |e|, RMS e and every energy by less than 1e-4 % (tests/test_convergence.py
#: asserts < 1 % together with a halved orifice band). The stiffest mode is the orifice's laminar
#: band at full opening with a near-zero pressure drop in the smallest chamber (up to ~4.8e4 1/s,
#: RK4 limit ~5.8e-5 s): it is reached only against an end stop at full opening, where RK4 stays
#: bounded but the low-pressure chamber is resolved coarsely; use --max-step-s 5e-5 to study that.
DEFAULT_MAX_STEP_S = 1.0e-4


@dataclass(frozen=True)
class IntegratorSettings:
    """Sub-stepping of the plant integrator."""

    max_step_s: float = DEFAULT_MAX_STEP_S

    def __post_init__(self) -> None:
        if not (math.isfinite(self.max_step_s) and self.max_step_s > 0.0):
            raise ParameterError(f"max_step_s must be finite and > 0, got {self.max_step_s!r}")

    def substeps(self, interval_s: float) -> int:
        """Number of equal sub-steps that cover ``interval_s`` with steps <= max_step_s."""
        return max(1, math.ceil(interval_s / self.max_step_s - 1e-9))


def rk4_step(
    model: PlantModel, t: float, x: Sequence[float], u: Input, params: PlantParams, h: float
) -> tuple[State, list[float]]:
    """One classical RK4 step; returns (x_next, energy increments over the step)."""
    rhs = model.rhs
    half = 0.5 * h
    k1, w1 = rhs(t, x, u, params)
    k2, w2 = rhs(t + half, [a + half * b for a, b in zip(x, k1, strict=True)], u, params)
    k3, w3 = rhs(t + half, [a + half * b for a, b in zip(x, k2, strict=True)], u, params)
    k4, w4 = rhs(t + h, [a + h * b for a, b in zip(x, k3, strict=True)], u, params)
    s = h / 6.0
    x_next = [
        a + s * (b + 2.0 * (c + d) + e) for a, b, c, d, e in zip(x, k1, k2, k3, k4, strict=True)
    ]
    dw = [s * (b + 2.0 * (c + d) + e) for b, c, d, e in zip(w1, w2, w3, w4, strict=True)]
    return model.project(x_next, u, params), dw


def advance(
    model: PlantModel,
    t: float,
    x: Sequence[float],
    u: Input,
    params: PlantParams,
    interval_s: float,
    settings: IntegratorSettings,
    energy: list[float] | None = None,
) -> State:
    """Advance the plant by ``interval_s`` with the input held (ZOH).

    ``energy`` (length ``N_POWER``), if given, is incremented in place with the integrals of
    the power terms over the interval.
    """
    if interval_s <= 0.0:
        return tuple(x)
    n = settings.substeps(interval_s)
    h = interval_s / n
    state: State = tuple(x)
    for i in range(n):
        state, dw = rk4_step(model, t + i * h, state, u, params, h)
        if energy is not None:
            energy[:] = [a + b for a, b in zip(energy, dw, strict=True)]
    return state
