"""The paper's five controllers as discrete-time objects, stepped once per sample.

Every controller gets the measured position (and the sample time) only, and returns the two
voltage commands (u1_v for the PDV, u2_v for the PRV), which the plant holds until the next sample
(zero-order hold). No I/O, no clock: time is an argument.

Gains are the paper's Table 2. The SMC law is this project's own design on the paper's gains:

    sliding variable  s = e'' + c2 e' + c1 e      (c1 = 900, c2 = 60: (p + 30)^2, critically damped)
    reaching law      s' = -k1 sat(s / phi)       (k1 = 500 m/s^3, boundary layer phi = 1 m/s^2)

with e = y - yd, e' and e'' taken from the ESO (without NDO) as e' = x2 - yd',
e'' = x3 - (b/m) x2 - yd'', and the equivalent control solved for u1 through the model
(g1, phi2, the extended state x4). The boundary layer keeps the discrete-time switching from
chattering: at the default 1 kHz a sign() law would jump s by k1*T = 0.5 m/s^2 per sample;
phi = 2 k1 T_ref with T_ref = 1 ms puts the in-layer pole at k1/phi = 500 1/s, which a 1 kHz loop
still resolves (|1 - 500 T| = 0.5). phi is fixed, not rate dependent, so that every rate runs the
same controller.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

from controller.model_terms import g1_gains, phi2
from controller.observer import ExtendedStateObserver, ObserverParams
from controller.supply_pressure import SupplyPressureParams, variable_supply_pressure
from controller.trajectory import Trajectory
from plant_emulator.errors import InvalidInput, ParameterError
from plant_emulator.params import BAR, PlantParams

CONTROLLER_NAMES = ("pid", "smc", "ofc", "ofdc", "ofdesc")


def _finite_positive(obj: object, *names: str) -> None:
    for name in names:
        v = getattr(obj, name)
        if not (math.isfinite(v) and v >= 0.0):
            raise ParameterError(f"{type(obj).__name__}.{name} must be finite and >= 0, got {v!r}")


@dataclass(frozen=True)
class PidGains:
    kp_v_per_m: float = 1400.0
    ki_v_per_m_s: float = 500.0
    kd_v_s_per_m: float = 0.0

    def __post_init__(self) -> None:
        _finite_positive(self, "kp_v_per_m", "ki_v_per_m_s", "kd_v_s_per_m")


@dataclass(frozen=True)
class SmcGains:
    k1_mps3: float = 500.0
    c1_per_s2: float = 900.0
    c2_per_s: float = 60.0
    boundary_layer_mps2: float = 1.0

    def __post_init__(self) -> None:
        _finite_positive(self, "k1_mps3", "c1_per_s2", "c2_per_s")
        if not (math.isfinite(self.boundary_layer_mps2) and self.boundary_layer_mps2 > 0.0):
            raise ParameterError("SmcGains.boundary_layer_mps2 must be finite and > 0")


@dataclass(frozen=True)
class BacksteppingGains:
    k1: float = 150.0
    k2: float = 500.0
    k3: float = 300.0

    def __post_init__(self) -> None:
        _finite_positive(self, "k1", "k2", "k3")


@dataclass(frozen=True)
class ControllerConfig:
    """Everything a controller needs besides the trajectory and the sample period."""

    model: PlantParams = field(default_factory=PlantParams)
    pid: PidGains = field(default_factory=PidGains)
    smc: SmcGains = field(default_factory=SmcGains)
    backstepping: BacksteppingGains = field(default_factory=BacksteppingGains)
    observer: ObserverParams = field(default_factory=ObserverParams)
    supply: SupplyPressureParams = field(default_factory=SupplyPressureParams)


class Controller(ABC):
    """A discrete-time position controller: ``step(t_s, position_m) -> (u1_v, u2_v)``."""

    name: str = ""

    def __init__(self, config: ControllerConfig, trajectory: Trajectory, period_s: float) -> None:
        if not (math.isfinite(period_s) and period_s > 0.0):
            raise ParameterError(f"controller period must be finite and > 0, got {period_s!r}")
        self.config = config
        self.model = config.model
        self.trajectory = trajectory
        self.period_s = period_s
        self.u1_v = 0.0
        self.u2_v = self.model.u2_for_pressure_v(config.supply.fixed_pressure_pa)
        self.error_m = 0.0  # y - yd at the last step
        self._started = False

    def reset(self) -> None:
        """Forget all state; the next step starts afresh."""
        self._started = False
        self.u1_v = 0.0
        self.u2_v = self.model.u2_for_pressure_v(self.config.supply.fixed_pressure_pa)
        self.error_m = 0.0

    def _saturate_u1(self, u1: float) -> float:
        lim = self.model.u1_limit_v
        if u1 != u1:  # NaN: never actuate it
            return 0.0
        return min(max(u1, -lim), lim)

    @abstractmethod
    def step(self, t_s: float, position_m: float) -> tuple[float, float]:
        """One sample: measured position in, (u1_v, u2_v) out.

        Raises :class:`InvalidInput` for a non-finite position or time, without touching the
        controller's state (the caller decides on the safe state).
        """

    @staticmethod
    def _check(t_s: float, position_m: float) -> None:
        if not (math.isfinite(position_m) and math.isfinite(t_s)):
            raise InvalidInput(f"non-finite measurement: t_s={t_s!r}, position_m={position_m!r}")

    def estimates(self) -> dict[str, float]:
        """Observer estimates for status frames and plots (empty without an observer)."""
        return {}

    def coast(self, position_m: float, missing: int) -> None:
        """``missing`` samples were lost before the one about to be stepped (``position_m``):
        carry the controller's state across the gap with the command it last gave.
        Default: nothing to carry."""
        return None


class Pid(Controller):
    """PID on e = yd - y (m -> V), conditional integration as anti-windup, fixed supply."""

    name = "pid"

    def reset(self) -> None:
        super().reset()
        self._integral = 0.0
        self._e_prev = 0.0

    def __init__(self, config: ControllerConfig, trajectory: Trajectory, period_s: float) -> None:
        super().__init__(config, trajectory, period_s)
        self._integral = 0.0
        self._e_prev = 0.0

    def coast(self, position_m: float, missing: int) -> None:
        """The error integral covers the lost samples too (error held at its last value)."""
        if self._started and missing > 0:
            self._integral += self._e_prev * self.period_s * missing

    def step(self, t_s: float, position_m: float) -> tuple[float, float]:
        self._check(t_s, position_m)
        g = self.config.pid
        yd = self.trajectory.reference(t_s)[0]
        e = yd - position_m
        self.error_m = -e
        if not self._started:
            self._e_prev = e
            self._started = True
        derivative = (e - self._e_prev) / self.period_s
        self._e_prev = e
        trial_integral = self._integral + e * self.period_s
        u = g.kp_v_per_m * e + g.ki_v_per_m_s * trial_integral + g.kd_v_s_per_m * derivative
        u_sat = self._saturate_u1(u)
        if u == u_sat or (u > u_sat) != (e > 0.0):  # integrate unless it deepens saturation
            self._integral = trial_integral
        self.u1_v = u_sat
        return self.u1_v, self.u2_v


class _ObserverBased(Controller):
    """Shared plumbing of the ESO-based controllers."""

    def coast(self, position_m: float, missing: int) -> None:
        """Propagate the observer across the lost samples, the position interpolated linearly
        (the observer's own first-order hold) and the last command held, so that the next step's
        update covers one period again."""
        if not self._started or missing <= 0 or not math.isfinite(position_m):
            return
        y0 = self.observer._y_prev
        total = missing + 1
        for i in range(1, total):
            self.observer.update(
                y0 + (position_m - y0) * i / total, self.u1_v, self.supply_pressure_pa
            )

    use_ndo = False

    def __init__(self, config: ControllerConfig, trajectory: Trajectory, period_s: float) -> None:
        super().__init__(config, trajectory, period_s)
        obs_params = ObserverParams(
            epsilon=config.observer.epsilon,
            alpha=config.observer.alpha,
            ndo_lambda_s=config.observer.ndo_lambda_s,
            use_ndo=self.use_ndo,
            discretisation=config.observer.discretisation,
        )
        self.observer = ExtendedStateObserver(config.model, obs_params, period_s)
        self._b_m = config.model.damping_nspm / config.model.mass_kg
        self.supply_pressure_pa = self.model.supply_pressure_command_pa(self.u2_v)

    def reset(self) -> None:
        super().reset()
        self.supply_pressure_pa = self.model.supply_pressure_command_pa(self.u2_v)

    def _observe(self, t_s: float, position_m: float) -> None:
        self._check(t_s, position_m)
        if self._started:
            self.observer.update(position_m, self.u1_v, self.supply_pressure_pa)
        else:
            self.observer.reset(position_m)
            self._started = True

    def _u1_from_numerator(self, numerator: float, ps_pa: float) -> float:
        z = self.observer.z
        g1_pos, g1_neg = g1_gains(self.model, z[0], z[2], ps_pa)
        return self._saturate_u1(numerator / (g1_pos if numerator >= 0.0 else g1_neg))

    def estimates(self) -> dict[str, float]:
        z = self.observer.z
        return {
            "x1_m": z[0],
            "x2_mps": z[1],
            "x3_mps2": z[2],
            "x4_mps3": z[3],
            "d1_mps2": self.observer.d1,
        }


class Smc(_ObserverBased):
    """Sliding mode control on ESO estimates (see the module docstring for the design)."""

    name = "smc"

    def step(self, t_s: float, position_m: float) -> tuple[float, float]:
        self._observe(t_s, position_m)
        g = self.config.smc
        yd, yd1, yd2, yd3 = self.trajectory.reference(t_s)
        z = self.observer.z
        x2, x3, x4 = z[1], z[2], z[3]
        ps = self.supply_pressure_pa
        e = position_m - yd
        self.error_m = e
        e_dot = x2 - yd1
        e_ddot = x3 - self._b_m * x2 - yd2
        s = e_ddot + g.c2_per_s * e_dot + g.c1_per_s2 * e
        sat = max(-1.0, min(1.0, s / g.boundary_layer_mps2))
        numerator = (
            -phi2(self.model, z[0], x2, x3, ps)
            - x4
            + self._b_m * (x3 - self._b_m * x2)
            + yd3
            - g.c2_per_s * e_ddot
            - g.c1_per_s2 * e_dot
            - g.k1_mps3 * sat
        )
        self.u1_v = self._u1_from_numerator(numerator, ps)
        return self.u1_v, self.u2_v


def backstepping_errors(
    gains: BacksteppingGains,
    b_m: float,
    ref: tuple[float, float, float, float],
    y: float,
    x2: float,
    x3: float,
    d1: float,
    x2_rate: float,
    d1_rate: float,
) -> tuple[float, float, float, float]:
    """(e2, e3, beta2, beta2c') of paper eqs 36-44 from the estimates; pure.

    beta2 = (b/m - k1 - k2) x2 - d1 + yd'' + (k1 + k2) yd' - (1 + k1 k2) e1. Its calculable
    derivative (eq 44) goes through yd (d/dt), e1 (with x1' replaced by x2_hat), x2_hat' and
    d1_hat', the latter two the observer's right-hand sides with their innovation terms.
    """
    k1, k2 = gains.k1, gains.k2
    yd, yd1, yd2, yd3 = ref
    e1 = y - yd
    e2 = x2 - yd1 + k1 * e1
    beta2 = b_m * x2 - d1 + yd2 - k1 * x2 + k1 * yd1 - e1 - k2 * e2
    kk = 1.0 + k1 * k2
    beta2c_dot = yd3 + (k1 + k2) * yd2 - kk * (x2 - yd1) + (b_m - k1 - k2) * x2_rate - d1_rate
    return e2, x3 - beta2, beta2, beta2c_dot


class Backstepping(_ObserverBased):
    """Output-feedback backstepping (paper eqs 36-46): OFC, OFDC, OFDESC."""

    name = "ofc"
    variable_pressure = False

    def step(self, t_s: float, position_m: float) -> tuple[float, float]:
        self._observe(t_s, position_m)
        obs = self.observer
        gains = self.config.backstepping
        yd, yd1, yd2, yd3 = self.trajectory.reference(t_s)
        z = obs.z
        x2, x3, x4 = z[1], z[2], z[3]
        d1 = obs.d1
        if self.variable_pressure:
            psd = variable_supply_pressure(self.model, self.config.supply, yd1, yd2, d1)
            step = self.config.supply.max_rate_pa_per_s * self.period_s / self.model.prv_gain_pa_per_v
            target = self.model.u2_for_pressure_v(psd)
            self.u2_v = min(max(target, self.u2_v - step), self.u2_v + step)  # rate limit
            self.supply_pressure_pa = self.model.supply_pressure_command_pa(self.u2_v)
        ps = self.supply_pressure_pa
        self.error_m = position_m - yd
        e2, e3, _, beta2c_dot = backstepping_errors(
            gains,
            self._b_m,
            (yd, yd1, yd2, yd3),
            position_m,
            x2,
            x3,
            d1,
            obs.x2_rate(position_m),
            obs.d1_rate(position_m),
        )
        numerator = -phi2(self.model, z[0], x2, x3, ps) - x4 + beta2c_dot - e2 - gains.k3 * e3
        self.u1_v = self._u1_from_numerator(numerator, ps)
        return self.u1_v, self.u2_v


class Ofc(Backstepping):
    """Backstepping + ESO, no NDO."""

    name = "ofc"


class Ofdc(Backstepping):
    """Backstepping + ESO + NDO, fixed supply pressure."""

    name = "ofdc"
    use_ndo = True


class Ofdesc(Backstepping):
    """OFDC + variable supply pressure (paper eqs 12-17)."""

    name = "ofdesc"
    use_ndo = True
    variable_pressure = True


_CLASSES: dict[str, type[Controller]] = {
    "pid": Pid,
    "smc": Smc,
    "ofc": Ofc,
    "ofdc": Ofdc,
    "ofdesc": Ofdesc,
}


def make_controller(
    name: str, config: ControllerConfig, trajectory: Trajectory, period_s: float
) -> Controller:
    """Build a controller by its (case-insensitive) name."""
    cls = _CLASSES.get(name.lower())
    if cls is None:
        raise ParameterError(
            f"unknown controller {name!r}; choose from {', '.join(CONTROLLER_NAMES)}"
        )
    return cls(config, trajectory, period_s)


__all__ = [
    "BAR",
    "CONTROLLER_NAMES",
    "Backstepping",
    "BacksteppingGains",
    "Controller",
    "ControllerConfig",
    "Ofc",
    "Ofdc",
    "Ofdesc",
    "Pid",
    "PidGains",
    "Smc",
    "SmcGains",
    "make_controller",
]
