"""Offline closed loop: plant + controller at a sample rate, no CAN. Pure computation.

One sample k at t_k = k T: the sensor reads the plant position (optionally through the wire
quantisation of the DBC), the controller steps and returns (u1, u2), the plant integrates
[t_k, t_{k+1}) with that command held (zero-order hold, no transport delay). This is also exactly
what lockstep ``hil run`` does over a bus.

The loop is compiled whole (:func:`run_samples`: the same plant and controller kernels the nodes
call once per sample), so a 10 s scenario takes tens of milliseconds once compiled.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numba import njit
from numpy.typing import NDArray

from controller import kernels as ctrl_kernels
from controller.controllers import Controller, ControllerConfig, make_controller
from controller.trajectory import Sine, Trajectory, trajectory_array
from plant_emulator import kernels as plant_kernels
from plant_emulator.errors import InvalidInput, ParameterError
from plant_emulator.hydraulics import params_array
from plant_emulator.integrator import IntegratorSettings
from plant_emulator.model import MODELS, N_POWER, POWER_INDEX, PlantModel
from plant_emulator.params import BAR, PlantParams, RigParams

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
    rig: RigParams = field(default_factory=RigParams)  # delays and sensor (ideal by default)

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

    def rig_array(self) -> NDArray[np.float64]:
        """The rig as the compiled loop takes it (see :func:`run_samples`)."""
        n_sub = self.integrator.substeps(self.period_s)
        q1, q2 = self.rig.delay_substeps(self.period_s, n_sub)
        r = self.rig
        return np.array(
            [q1, q2, r.sensor_noise_m, r.sensor_quantum_m, r.sensor_seed, 0.0, self.plant.u2_min_v],
            dtype=np.float64,
        )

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
    """Per-sample record of the plant's true state, shared by ``hil sim`` and the emulator.

    The loop stores only what it has (time, state at the sample's start, command applied) into
    preallocated arrays; every derived column (pressures, x3, its rate, the lumped disturbance
    the ESO estimates, d1, d2, supply flow) is computed afterwards, vectorised and compiled, by
    :meth:`columns`. Recording therefore costs the loop no more than three array writes.
    """

    def __init__(self, n: int, model: PlantModel, params: PlantParams, config: ControllerConfig):
        self.model = model
        self.params = params
        self.config = config
        self.t = np.full(n, np.nan)
        self.states = np.full((n, model.n_state), np.nan)
        self.u = np.full((n, 2), np.nan)

    def record(self, k: int, t: float, x: Sequence[float], u: tuple[float, float]) -> None:
        self.t[k] = t
        self.states[k] = x
        self.u[k, 0] = u[0]
        self.u[k, 1] = u[1]

    def columns(self, n: int | None = None) -> dict[str, NDArray[np.float64]]:
        """The PLANT_SERIES columns of the first ``n`` samples (default all)."""
        n = self.t.shape[0] if n is None else n
        return plant_columns(
            self.model, self.params, self.config, self.t[:n], self.states[:n], self.u[:n]
        )

    @property
    def cols(self) -> dict[str, NDArray[np.float64]]:
        return self.columns()


def plant_columns(
    model: PlantModel,
    params: PlantParams,
    config: ControllerConfig,
    t: NDArray[np.float64],
    states: NDArray[np.float64],
    u: NDArray[np.float64],
) -> dict[str, NDArray[np.float64]]:
    """PLANT_SERIES from recorded (t, state, command), computed after the run."""
    t = np.ascontiguousarray(t, dtype=np.float64)
    states = np.ascontiguousarray(states, dtype=np.float64)
    u = np.ascontiguousarray(u, dtype=np.float64)
    out = np.full((t.shape[0], 8), np.nan)
    plant_kernels.record_outputs(model.model_id, t, states, u, params_array(params), out)
    lumped = np.full(t.shape[0], np.nan)
    _lumped_series(params_array(config.model), states, u, out, lumped)
    return {
        "t_s": t.copy(),
        "y_m": states[:, 0].copy(),
        "u1_v": u[:, 0].copy(),
        "u2_v": u[:, 1].copy(),
        "v_mps": states[:, 1].copy(),
        "p1_pa": out[:, 0],
        "p2_pa": out[:, 1],
        "ps_pa": out[:, 2],
        "x3_mps2": out[:, 3],
        "x3_rate_mps3": out[:, 4],
        "lumped_x4_mps3": lumped,
        "d1_mps2": out[:, 5],
        "d2_mps3": out[:, 6],
        "supply_flow_m3ps": out[:, 7],
    }


@njit(cache=True, error_model="numpy")
def _lumped_series(
    p_ctrl: NDArray[np.float64],
    states: NDArray[np.float64],
    u: NDArray[np.float64],
    out: NDArray[np.float64],
    lumped: NDArray[np.float64],
) -> None:
    """x3' minus the controller model's g1 u1 + phi2 at the true state: the ESO's x4 target."""
    for k in range(states.shape[0]):
        lumped[k] = ctrl_kernels.lumped_disturbance(
            p_ctrl, states[k, 0], states[k, 1], out[k, 3], out[k, 4], u[k, 0], out[k, 2]
        )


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


@dataclass(frozen=True)
class Quantisation:
    """The wire's resolution of position and commands, as the compiled loop applies it.

    Each row is (enabled, scale, offset, min, max, si_per_unit) of one DBC signal: position_m,
    u1_v, u2_v. A value is quantised as the codec encodes then decodes it,
    ``(round((v/si - offset)/scale) * scale + offset) * si``; a value outside [min, max] is
    passed unchanged (the sensor would report a fault, the codec would refuse the command).
    Built from a device profile by :meth:`hil.wire.WireModel.quantisation`.
    """

    table: NDArray[np.float64]

    @staticmethod
    def none() -> Quantisation:
        return Quantisation(np.zeros((3, 6)))


@njit(cache=True, error_model="numpy")
def quantise(value: float, q: NDArray[np.float64]) -> float:
    """``value`` through one signal's resolution (see :class:`Quantisation`)."""
    if q[0] == 0.0:
        return value
    scale = q[1]
    phys = value / q[5]
    tol = 1e-9 * abs(scale)
    if phys < q[3] - tol or phys > q[4] + tol:
        return value
    raw = np.rint((phys - q[2]) / scale)
    return (raw * scale + q[2]) * q[5]


#: Columns of the compiled loop's record, in order.
_REC = ("t_s", "yd_m", "y_meas_m", "u1_v", "u2_v")
_REC_STATE = len(_REC)  # then the plant state (7 slots), then the estimate z (5)
_REC_Z = _REC_STATE + plant_kernels.N_STATE
_REC_COLS = _REC_Z + 5


@njit(cache=True, error_model="numpy")
def interval_segments(
    k: int,
    n_sub: int,
    q1: int,
    q2: int,
    u_hist: NDArray[np.float64],
    u1_init: float,
    u2_init: float,
    bounds: NDArray[np.int64],
    u1s: NDArray[np.float64],
    u2s: NDArray[np.float64],
) -> int:
    """The command segments of interval k when the command of sample i acts from sub-step
    i n_sub + q (per channel): returns their number (1..3) into bounds/u1s/u2s."""
    m1, j1 = q1 // n_sub, q1 % n_sub
    m2, j2 = q2 // n_sub, q2 % n_sub
    bounds[0] = 0
    n = 1
    if j1 > 0:
        bounds[n] = j1
        n += 1
    if j2 > 0 and j2 != j1:
        bounds[n] = j2
        n += 1
    if n == 3 and bounds[2] < bounds[1]:
        bounds[1], bounds[2] = bounds[2], bounds[1]
    for seg in range(n):
        j = bounds[seg]
        i1 = k - m1 - (1 if j < j1 else 0)
        i2 = k - m2 - (1 if j < j2 else 0)
        u1s[seg] = u_hist[i1, 0] if i1 >= 0 else u1_init
        u2s[seg] = u_hist[i2, 1] if i2 >= 0 else u2_init
    return n


@njit(cache=True, error_model="numpy")
def run_samples(
    k0: int,
    k1: int,
    model: int,
    pp: NDArray[np.float64],
    cp: NDArray[np.float64],
    cc: NDArray[np.float64],
    co: NDArray[np.float64],
    cs: NDArray[np.float64],
    tr: NDArray[np.float64],
    x: NDArray[np.float64],
    energy: NDArray[np.float64],
    period: float,
    n_sub: int,
    quant: NDArray[np.float64],
    rig: NDArray[np.float64],
    observer: bool,
    rec: NDArray[np.float64],
    applied: NDArray[np.float64],
) -> int:
    """Samples k0..k1-1 of the offline closed loop, compiled whole: measure (the sensor, then
    the wire's resolution), control step, record, integrate the period with the commands in
    force (each delayed as the rig says).

    ``rig`` = (u1 delay in sub-steps, u2 delay in sub-steps, sensor noise m, sensor quantum m,
    seed, u1 before any command, u2 before any command). ``applied[k]`` gets the commands in
    force at the end of interval k. Returns -1, or the first sample whose measurement was not
    finite (the loop stops there)."""
    h = period / n_sub
    n_state = x.shape[0]
    q1 = int(rig[0])
    q2 = int(rig[1])
    seed = int(rig[4])
    bounds = np.zeros(4, dtype=np.int64)
    u1s = np.zeros(4)
    u2s = np.zeros(4)
    hist = rec[:, 3:5]
    for k in range(k0, k1):
        t = k * period
        y_sensor = plant_kernels.sensor_reading(x[0], k, rig[2], rig[3], seed)
        y_meas = quantise(y_sensor, quant[0])
        if not math.isfinite(y_meas):
            return k
        u1, u2 = ctrl_kernels.step_on_trajectory(cp, cc, co, cs, tr, t, y_meas)
        yd = cs[ctrl_kernels.S_YD]
        u1 = quantise(u1, quant[1])
        u2 = quantise(u2, quant[2])
        rec[k, 0] = t
        rec[k, 1] = yd
        rec[k, 2] = y_meas
        rec[k, 3] = u1
        rec[k, 4] = u2
        for i in range(n_state):
            rec[k, 5 + i] = x[i]
        if observer:
            for i in range(5):
                rec[k, 12 + i] = cs[ctrl_kernels.S_Z + i]
        if q1 == 0 and q2 == 0:
            plant_kernels.advance_substeps(model, t, 0, n_sub, x, u1, u2, pp, h, energy)
            applied[k, 0] = u1
            applied[k, 1] = u2
            continue
        n_seg = interval_segments(k, n_sub, q1, q2, hist, rig[5], rig[6], bounds, u1s, u2s)
        for seg in range(n_seg):
            j1 = bounds[seg + 1] if seg + 1 < n_seg else n_sub
            plant_kernels.advance_substeps(
                model, t, bounds[seg], j1, x, u1s[seg], u2s[seg], pp, h, energy
            )
        applied[k, 0] = u1s[n_seg - 1]
        applied[k, 1] = u2s[n_seg - 1]
    return -1


def simulate(
    controller_name: str,
    scenario: Scenario,
    config: ControllerConfig | None = None,
    measure: Quantiser | None = None,
    actuate: Actuator | None = None,
    progress: Callable[[float], None] | None = None,
    quantisation: Quantisation | None = None,
) -> SimResult:
    """Run one controller on the scenario.

    ``quantisation`` models the wire's resolution inside the compiled loop. ``measure`` and
    ``actuate`` are arbitrary Python hooks on the measurement and the command (a custom wire
    model, a delay study); with them, or with a trajectory that is not built in, the loop runs in
    Python around the same compiled steps (same results, slower)."""
    config = config or ControllerConfig()
    model = scenario.model
    params = scenario.plant
    period = scenario.period_s
    n = scenario.samples
    ctrl = make_controller(controller_name, config, scenario.trajectory, period)
    x = np.array(
        model.initial_state(
            params, scenario.initial_supply_pressure_pa, scenario.initial_position_m
        ),
        dtype=np.float64,
    )
    kinetic0 = 0.5 * params.mass_kg * x[1] * x[1]
    energy = np.zeros(N_POWER)
    n_sub = scenario.integrator.substeps(period)
    rec = np.full((n, _REC_COLS), np.nan)
    pp = params_array(params)
    cp, cc, co, cs = ctrl.arrays
    tr = trajectory_array(scenario.trajectory)
    quant = (quantisation or Quantisation.none()).table
    rig = scenario.rig_array()
    applied = np.full((n, 2), np.nan)
    observer = ctrl.observer is not None
    chunks = 20 if progress is not None else 1
    bounds = np.linspace(0, n, chunks + 1).round().astype(int)
    if tr is not None and measure is None and actuate is None:
        for a, b in itertools.pairwise(bounds):
            bad = run_samples(
                int(a),
                int(b),
                model.model_id,
                pp,
                cp,
                cc,
                co,
                cs,
                tr,
                x,
                energy,
                period,
                n_sub,
                quant,
                rig,
                observer,
                rec,
                applied,
            )
            if bad >= 0:
                raise InvalidInput(
                    f"non-finite measurement: t_s={bad * period!r}, position_m={x[0]!r}"
                )
            if progress is not None:
                progress(b / n)
    else:
        _python_loop(
            ctrl,
            model,
            pp,
            x,
            energy,
            period,
            n_sub,
            quant,
            measure,
            actuate,
            rec,
            progress,
            observer,
            rig,
            applied,
        )
    recorder = PlantRecorder(n, model, params, config)
    recorder.t[:] = rec[:, 0]
    recorder.states[:] = rec[:, _REC_STATE : _REC_STATE + model.n_state]
    recorder.u[:] = (
        applied  # what acted (the emulator's convention: in force at the interval's end)
    )
    ccols = {
        "yd_m": rec[:, 1].copy(),
        "y_meas_m": rec[:, 2].copy(),
        **{name: rec[:, _REC_Z + i].copy() for i, name in enumerate(CONTROLLER_SERIES[2:])},
    }
    diverged_at: float | None = None
    if observer:
        bad_rows = np.flatnonzero(~np.all(np.isfinite(rec[:, _REC_Z : _REC_Z + 5]), axis=1))
        if bad_rows.size:
            diverged_at = float(rec[bad_rows[0], 0])
    names = list(POWER_INDEX)
    return SimResult(
        controller=controller_name.upper(),
        scenario=scenario,
        series=merge_series(recorder.cols, ccols),
        energy_j={name: float(energy[i]) for i, name in enumerate(names)},
        kinetic_change_j=0.5 * params.mass_kg * x[1] * x[1] - kinetic0,
        steps_total=n * n_sub,
        diverged_at_s=diverged_at,
    )


def _python_loop(
    ctrl: Controller,
    model: PlantModel,
    pp: NDArray[np.float64],
    x: NDArray[np.float64],
    energy: NDArray[np.float64],
    period: float,
    n_sub: int,
    quant: NDArray[np.float64],
    measure: Quantiser | None,
    actuate: Actuator | None,
    rec: NDArray[np.float64],
    progress: Callable[[float], None] | None,
    observer: bool,
    rig: NDArray[np.float64],
    applied: NDArray[np.float64],
) -> None:
    """The loop of :func:`run_samples` in Python, for Python hooks and custom trajectories."""
    n = rec.shape[0]
    h = period / n_sub
    every = max(1, n // 20)
    n_state = x.shape[0]
    s = ctrl.arrays[3]
    bounds = np.zeros(4, dtype=np.int64)
    u1s = np.zeros(4)
    u2s = np.zeros(4)
    for k in range(n):
        t = k * period
        y = float(plant_kernels.sensor_reading(x[0], k, rig[2], rig[3], int(rig[4])))
        y_meas = measure(y) if measure is not None else float(quantise(y, quant[0]))
        u1, u2 = ctrl.step(t, y_meas)
        if actuate is not None:
            u1, u2 = actuate(u1, u2)
        else:
            u1, u2 = float(quantise(u1, quant[1])), float(quantise(u2, quant[2]))
        rec[k, 0:5] = (t, ctrl.trajectory.reference(t)[0], y_meas, u1, u2)
        rec[k, 5 : 5 + n_state] = x
        if observer:
            rec[k, _REC_Z : _REC_Z + 5] = s[ctrl_kernels.S_Z : ctrl_kernels.S_Z + 5]
        n_seg = interval_segments(
            k, n_sub, int(rig[0]), int(rig[1]), rec[:, 3:5], rig[5], rig[6], bounds, u1s, u2s
        )
        for seg in range(n_seg):
            j1 = int(bounds[seg + 1]) if seg + 1 < n_seg else n_sub
            plant_kernels.advance_substeps(
                model.model_id, t, int(bounds[seg]), j1, x, u1s[seg], u2s[seg], pp, h, energy
            )
        applied[k] = (u1s[n_seg - 1], u2s[n_seg - 1])
        if progress is not None and (k + 1) % every == 0:
            progress((k + 1) / n)
