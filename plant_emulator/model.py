"""The cylinder's equations of motion: the typed Python API over the compiled physics.

The equations themselves are in :mod:`plant_emulator.kernels` (numba), once; this module wraps
them for callers that hold a :class:`~plant_emulator.params.PlantParams` and tuples (tests,
set-up, analysis). Loops call the kernels directly. No I/O, no clock.

Two models share one interface (see :class:`PlantModel`):

* ``PHYSICAL`` (default): state (y, v, p1, p2, ps), paper eqs 1-6 with independent chamber
  pressures. This is what a real single-rod cylinder does.
* ``REDUCED``: state (y, v, x3, ps) with x3 = A1 pL / m, the paper's eqs 7-11, which assume
  eq 8 (p1 = (n ps + pL)/(1+n), p2 = (ps - pL)/(1+n)). This is what the paper simulated.

In both, ps is a state so that the PRV may have a first-order lag; with the static PRV
(``prv_time_constant_s == 0``) ps is algebraic, ps = krv*sat(u2), and :func:`project` keeps the
state entry equal to it.

Every right-hand side also returns the instantaneous power terms of the energy accounting
(:data:`POWER_TERMS`), so that the integrator integrates them with exactly the same quadrature as
the state: a balance that holds pointwise then holds for the integrals to rounding error.

Physical limits, documented choices:

* Cavitation: absolute pressures may not fall below ``min_pressure_pa``. A chamber at the limit
  does not depressurise further (its dp/dt is clipped at zero) and :func:`project` clips the state
  after each step. Oil that "cavitates" is thus lost volume, which shows up as a residual of the
  cylinder energy balance (reported, never hidden).
* End stops: a stiff spring-damper beyond ``stroke_min_m``/``stroke_max_m`` that only pushes.
* Orifices: ``Q = kt u dp / (dp^2 + dp_t^2)^(1/4)``, equal to ``kt u ssqrt(dp)`` outside a laminar
  band of width ``dp_t`` around dp = 0 (see tests/test_convergence.py for its effect).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

from plant_emulator import kernels
from plant_emulator.hydraulics import g_functions as _g_functions
from plant_emulator.hydraulics import orifice_flow, params_array
from plant_emulator.params import PlantParams

State = tuple[float, ...]
Input = tuple[float, float]  # (u1_v, u2_v)

#: Names of the power terms (W) returned next to the state derivative, in order.
POWER_TERMS: tuple[str, ...] = (
    "supply_pressure",  # ps itself (Pa): its integral times a pump flow is a pump's supply energy
    "supply",  # ps * Qp: paper-style supply power of the configured pump
    "drawn",  # ps*Qs - pr*Qr: hydraulic power drawn from the supply line by the valve
    "throttle_in",  # meter-in loss across the PDV
    "throttle_out",  # meter-out loss across the PDV
    "cylinder",  # p1 Q1 - p2 Q2: hydraulic power into the cylinder
    "mechanical",  # (p1 A1 - p2 A2) v
    "leakage",  # Ct (p1 - p2)^2
    "compression",  # p1 V1/be (dp1 - D1) + p2 V2/be (dp2 - D2): stored by oil compression
    "damping",  # b v^2
    "load",  # -m d1 v: work done against the load/disturbance force
    "end_stop",  # -F_stop v: work absorbed by the end stops
    "overflow",  # ps * max(Qp - Qs, 0): pump flow the PRV spills to tank
    "deficit",  # ps * max(Qs - Qp, 0): flow the valve draws that the pump cannot supply
    "supply_flow",  # Qs (m^3/s): its integral is the volume drawn
)
N_POWER = len(POWER_TERMS)
POWER_INDEX = {name: i for i, name in enumerate(POWER_TERMS)}
assert N_POWER == kernels.N_POWER and POWER_INDEX["supply_flow"] == kernels.I_SUPPLY_FLOW
N_STATE = kernels.N_STATE

Rhs = Callable[[float, Sequence[float], Input, PlantParams], tuple[State, State]]

__all__ = ["orifice_flow"]


def _state7(x: Sequence[float]) -> tuple[float, float, float, float, float, float, float]:
    v = [float(a) for a in x] + [0.0] * (7 - len(x))
    return v[0], v[1], v[2], v[3], v[4], v[5], v[6]


def _rhs(model_id: int) -> Rhs:
    def rhs(t: float, x: Sequence[float], u: Input, p: PlantParams) -> tuple[State, State]:
        arr = params_array(p)
        d1, d2 = kernels.disturbance(arr, float(t))
        d = kernels.rhs(model_id, d1, d2, *_state7(x), float(u[0]), float(u[1]), arr)
        return tuple(float(v) for v in d[:N_STATE]), tuple(float(v) for v in d[N_STATE:])

    return rhs


#: Physical model (eqs 1-6): derivative of (y, v, p1, p2, ps, spool xs, spool vs) and the
#: power terms.
physical_rhs = _rhs(kernels.PHYSICAL_ID)
#: Reduced model (eqs 10-11, /A1 typo removed): derivative of (y, v, x3, ps, -, spool xs,
#: spool vs) and the power terms.
reduced_rhs = _rhs(kernels.REDUCED_ID)


def _project(model_id: int) -> Callable[[Sequence[float], Input, PlantParams], State]:
    def project(x: Sequence[float], u: Input, p: PlantParams) -> State:
        arr = params_array(p)
        x7 = _state7(x)
        out = kernels.project(model_id, *x7[:5], float(u[1]), arr)
        xs, vs = kernels.project_spool(arr, x7[5], x7[6])
        return (*(float(v) for v in out), float(xs), float(vs))

    return project


physical_project = _project(kernels.PHYSICAL_ID)
reduced_project = _project(kernels.REDUCED_ID)


def physical_pressures(x: Sequence[float], u: Input, p: PlantParams) -> tuple[float, float, float]:
    """(p1, p2, ps) in Pa: ps algebraic (static PRV) or the lagged state."""
    ps = x[4] if p.prv_time_constant_s > 0.0 else p.supply_pressure_command_pa(u[1])
    return x[2], x[3], ps


def reduced_pressures(x: Sequence[float], u: Input, p: PlantParams) -> tuple[float, float, float]:
    """(p1, p2, ps) from eq 8: p1 = (n ps + pL)/(1+n), p2 = (ps - pL)/(1+n), pL = m x3/A1."""
    p1, p2, ps = kernels.reduced_pressures(float(x[2]), float(x[3]), float(u[1]), params_array(p))
    return float(p1), float(p2), float(ps)


def physical_initial_state(p: PlantParams, ps0_pa: float, y0_m: float = 0.0) -> State:
    """At rest, pressures balanced per eq 8 with pL = 0 (no net force), spool centred."""
    p1, p2 = p.balanced_pressures_pa(ps0_pa)
    return (y0_m, 0.0, p1, p2, ps0_pa, 0.0, 0.0)


def reduced_initial_state(p: PlantParams, ps0_pa: float, y0_m: float = 0.0) -> State:
    """At rest, zero load pressure, spool centred (slot 4 is unused)."""
    return (y0_m, 0.0, 0.0, ps0_pa, 0.0, 0.0, 0.0)


def g_functions(y: float, p: PlantParams) -> tuple[float, float]:
    """(A1/V1 + A2/V2, A1^2/V1 + A2^2/V2): the geometry in g1, g2, g3 (paper eq 11)."""
    ga, gb = _g_functions(params_array(p), float(y))
    return float(ga), float(gb)


# --------------------------------------------------------------------------- model registry


@dataclass(frozen=True)
class PlantModel:
    """One plant model: its compiled id, right-hand side, constraints, outputs, initial state."""

    name: str
    model_id: int  # kernels.PHYSICAL_ID / REDUCED_ID: what the compiled kernels take
    state_names: tuple[str, ...]
    rhs: Rhs
    project: Callable[[Sequence[float], Input, PlantParams], State]
    pressures: Callable[[Sequence[float], Input, PlantParams], tuple[float, float, float]]
    initial_state: Callable[..., State]

    @property
    def n_state(self) -> int:
        return len(self.state_names)

    def derivatives(self, t: float, x: Sequence[float], u: Input, params: PlantParams) -> State:
        """dx/dt at (t, x, u): the python-control style ``updfcn``."""
        return self.rhs(t, x, u, params)[0]


PHYSICAL = PlantModel(
    name="physical",
    model_id=kernels.PHYSICAL_ID,
    state_names=(
        "position_m",
        "velocity_mps",
        "p1_pa",
        "p2_pa",
        "ps_pa",
        "spool_v",
        "spool_rate_vps",
    ),
    rhs=physical_rhs,
    project=physical_project,
    pressures=physical_pressures,
    initial_state=physical_initial_state,
)
REDUCED = PlantModel(
    name="reduced",
    model_id=kernels.REDUCED_ID,
    state_names=(
        "position_m",
        "velocity_mps",
        "x3_mps2",
        "ps_pa",
        "unused",
        "spool_v",
        "spool_rate_vps",
    ),
    rhs=reduced_rhs,
    project=reduced_project,
    pressures=reduced_pressures,
    initial_state=reduced_initial_state,
)
MODELS = {m.name: m for m in (PHYSICAL, REDUCED)}


def derivatives(t: float, x: Sequence[float], u: Input, params: PlantParams) -> State:
    """dx/dt of the physical model (the default plant)."""
    return physical_rhs(t, x, u, params)[0]
