"""Offline closed loop: plant + controller at a sample rate, no CAN. Pure computation.

One sample k at t_k = k T: the sensor reads the plant position (optionally through the wire
quantisation of the DBC), the controller steps and returns (u1, u2), the plant integrates
[t_k, t_{k+1}) with that command held (zero-order hold, no transport delay). This is also exactly
what lockstep ``hil run`` does over a bus.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from controller.controllers import ControllerConfig, make_controller
from controller.trajectory import Sine, Trajectory
from plant_emulator.errors import ParameterError
from plant_emulator.integrator import IntegratorSettings, advance
from plant_emulator.model import MODELS, N_POWER, POWER_INDEX, PlantModel
from plant_emulator.params import BAR, PlantParams

Quantiser = Callable[[float], float]
Actuator = Callable[[float, float], tuple[float, float]]

DEFAULT_RATE_HZ = 1000.0
PAPER_DURATION_S = 10.0


@dataclass(frozen=True)
class Scenario:
    """What to simulate: plant, trajectory, rate and duration."""

    trajectory: Trajectory = field(default_factory=Sine)
    duration_s: float = PAPER_DURATION_S
    rate_hz: float = DEFAULT_RATE_HZ
    plant_model: str = "physical"
    plant: PlantParams = field(default_factory=PlantParams)
    integrator: IntegratorSettings = field(default_factory=IntegratorSettings)
    initial_supply_pressure_pa: float = 50.0 * BAR
    initial_position_m: float = 0.0

    def __post_init__(self) -> None:
        if self.plant_model not in MODELS:
            raise ParameterError(
                f"unknown plant model {self.plant_model!r}; choose {sorted(MODELS)}"
            )
        for name in ("duration_s", "rate_hz", "initial_supply_pressure_pa"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ParameterError(f"Scenario.{name} must be finite and > 0, got {v!r}")
        if not math.isfinite(self.initial_position_m):
            raise ParameterError("Scenario.initial_position_m must be finite")

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def samples(self) -> int:
        return max(1, round(self.duration_s * self.rate_hz))

    @property
    def model(self) -> PlantModel:
        return MODELS[self.plant_model]

    @property
    def metric_window_s(self) -> tuple[float, float]:
        """The paper's steady-state window [2, 10] s; the last 80 % for runs shorter than 2.5 s."""
        start = 2.0 if self.duration_s > 2.5 else 0.2 * self.duration_s
        return (start, self.duration_s)


#: Columns the plant side records at every sample (true states, SI units).
PLANT_SERIES = (
    "t_s",
    "y_m",
    "u1_v",
    "u2_v",
    "v_mps",
    "p1_pa",
    "p2_pa",
    "ps_pa",
    "x3_mps2",  # true A1 pL/m = (p1 A1 - p2 A2)/m
    "x3_rate_mps3",  # true d(x3)/dt
    "lumped_x4_mps3",  # true x3' - (g1 u1 + phi2) from the controller's model: what x4 estimates
    "d1_mps2",
    "d2_mps3",
    "supply_flow_m3ps",
)
#: Columns the controller side records (its measurement, reference and estimates).
CONTROLLER_SERIES = (
    "yd_m",
    "y_meas_m",
    "x1_hat_m",
    "x2_hat_mps",
    "x3_hat_mps2",
    "x4_hat_mps3",
    "d1_hat_mps2",
)
SERIES = (
    *PLANT_SERIES[:1],
    "yd_m",
    "y_m",
    "y_meas_m",
    "error_m",
    *PLANT_SERIES[2:],
    *CONTROLLER_SERIES[2:],
)
ESTIMATE_KEYS = {
    "x1_hat_m": "x1_m",
    "x2_hat_mps": "x2_mps",
    "x3_hat_mps2": "x3_mps2",
    "x4_hat_mps3": "x4_mps3",
    "d1_hat_mps2": "d1_mps2",
}


class PlantRecorder:
    """Per-sample record of the plant's true state, shared by ``hil sim`` and the emulator."""

    def __init__(self, n: int, model: PlantModel, params: PlantParams, config: ControllerConfig):
        self.cols = {name: np.full(n, np.nan) for name in PLANT_SERIES}
        self.model = model
        self.params = params
        self.config = config
        self.qs_index = POWER_INDEX["supply_flow"]

    def record(self, k: int, t: float, x: tuple[float, ...], u: tuple[float, float]) -> None:
        model, params = self.model, self.params
        a1, a2, m = params.area_piston_m2, params.area_rod_side_m2, params.mass_kg
        dx, powers = model.rhs(t, x, u, params)
        p1, p2, ps = model.pressures(x, u, params)
        x3_true = (p1 * a1 - p2 * a2) / m
        x3_rate = dx[2] if model.name == "reduced" else (a1 * dx[2] - a2 * dx[3]) / m
        c = self.cols
        c["t_s"][k] = t
        c["y_m"][k] = x[0]
        c["u1_v"][k] = u[0]
        c["u2_v"][k] = u[1]
        c["v_mps"][k] = x[1]
        c["p1_pa"][k] = p1
        c["p2_pa"][k] = p2
        c["ps_pa"][k] = ps
        c["x3_mps2"][k] = x3_true
        c["x3_rate_mps3"][k] = x3_rate
        c["lumped_x4_mps3"][k] = _lumped_disturbance(
            self.config, x[0], x[1], x3_true, x3_rate, u[0], ps
        )
        c["d1_mps2"][k] = params.disturbance.d1(t)
        c["d2_mps3"][k] = params.disturbance.d2(t)
        c["supply_flow_m3ps"][k] = powers[self.qs_index]


def merge_series(
    plant: dict[str, NDArray[np.float64]], ctrl: dict[str, NDArray[np.float64]]
) -> dict[str, NDArray[np.float64]]:
    """The full SERIES table from the plant's and the controller's records of the same samples."""
    out = {**plant, **ctrl}
    out["error_m"] = plant["y_m"] - ctrl["yd_m"]
    return {name: out[name] for name in SERIES}


@dataclass
class SimResult:
    """Time series and final energy integrals of one closed-loop run."""

    controller: str
    scenario: Scenario
    series: dict[str, NDArray[np.float64]]
    energy_j: dict[str, float]
    kinetic_change_j: float
    steps_total: int
    diverged_at_s: float | None = None  # first sample with non-finite observer estimates

    def window_mask(self) -> NDArray[np.bool_]:
        lo, hi = self.scenario.metric_window_s
        t = self.series["t_s"]
        return (t >= lo - 1e-12) & (t <= hi + 1e-12)


def _lumped_disturbance(
    config: ControllerConfig, y: float, v: float, x3: float, x3_rate: float, u1: float, ps: float
) -> float:
    """x3' minus the controller model's g1 u1 + phi2 at the true state: the ESO's x4 target."""
    from controller.model_terms import g1_gains, phi2

    g1p, g1n = g1_gains(config.model, y, x3, ps)
    return x3_rate - (g1p if u1 >= 0.0 else g1n) * u1 - phi2(config.model, y, v, x3, ps)


def simulate(
    controller_name: str,
    scenario: Scenario,
    config: ControllerConfig | None = None,
    measure: Quantiser | None = None,
    actuate: Actuator | None = None,
    progress: Callable[[float], None] | None = None,
) -> SimResult:
    """Run one controller on the scenario. ``measure``/``actuate`` model the wire format."""
    config = config or ControllerConfig()
    model = scenario.model
    params = scenario.plant
    period = scenario.period_s
    n = scenario.samples
    ctrl = make_controller(controller_name, config, scenario.trajectory, period)
    x = model.initial_state(
        params, scenario.initial_supply_pressure_pa, scenario.initial_position_m
    )
    energy = [0.0] * N_POWER
    recorder = PlantRecorder(n, model, params, config)
    ccols = {name: np.full(n, np.nan) for name in CONTROLLER_SERIES}
    traj = scenario.trajectory
    settings = scenario.integrator
    progress_every = max(1, n // 20)
    kinetic0 = 0.5 * params.mass_kg * x[1] * x[1]
    diverged_at: float | None = None
    for k in range(n):
        t = k * period
        y_meas = measure(x[0]) if measure is not None else x[0]
        u1, u2 = ctrl.step(t, y_meas)
        if actuate is not None:
            u1, u2 = actuate(u1, u2)
        u = (u1, u2)
        recorder.record(k, t, x, u)
        ccols["yd_m"][k] = traj.reference(t)[0]
        ccols["y_meas_m"][k] = y_meas
        est = ctrl.estimates()
        for col, key in ESTIMATE_KEYS.items():
            ccols[col][k] = est.get(key, math.nan)
        if diverged_at is None and est and not all(math.isfinite(v) for v in est.values()):
            diverged_at = t
        x = advance(model, t, x, u, params, period, settings, energy)
        if progress is not None and (k + 1) % progress_every == 0:
            progress((k + 1) / n)
    names = list(POWER_INDEX)
    return SimResult(
        controller=controller_name.upper(),
        scenario=scenario,
        series=merge_series(recorder.cols, ccols),
        energy_j={name: energy[i] for i, name in enumerate(names)},
        kinetic_change_j=0.5 * params.mass_kg * x[1] * x[1] - kinetic0,
        steps_total=n * settings.substeps(period),
        diverged_at_s=diverged_at,
    )
