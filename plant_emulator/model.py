"""The cylinder's equations of motion: pure functions, no I/O, no clock.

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

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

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

Rhs = Callable[[float, Sequence[float], Input, PlantParams], tuple[State, State]]


def orifice_flow(k_u: float, dp: float, dp_t: float) -> float:
    """Regularised turbulent orifice: k_u * dp / (dp^2 + dp_t^2)^(1/4) (-> k_u*ssqrt(dp))."""
    return k_u * dp / math.sqrt(math.sqrt(dp * dp + dp_t * dp_t))


def supply_pressure_pa(x: Sequence[float], u: Input, p: PlantParams) -> float:
    """Supply pressure the valve sees: algebraic (static PRV) or the lagged state."""
    if p.prv_time_constant_s > 0.0:
        return x[-1]
    return p.supply_pressure_command_pa(u[1])


def _prv_rate(ps: float, u: Input, p: PlantParams) -> float:
    if p.prv_time_constant_s > 0.0:
        return (p.supply_pressure_command_pa(u[1]) - ps) / p.prv_time_constant_s
    return 0.0


def _end_stop_force(y: float, v: float, p: PlantParams) -> float:
    if y > p.stroke_max_m:
        return min(
            0.0, -p.end_stop_stiffness_npm * (y - p.stroke_max_m) - p.end_stop_damping_nspm * v
        )
    if y < p.stroke_min_m:
        return max(
            0.0, p.end_stop_stiffness_npm * (p.stroke_min_m - y) - p.end_stop_damping_nspm * v
        )
    return 0.0


def _volumes(y: float, p: PlantParams) -> tuple[float, float]:
    # Guard against a volume collapsing inside an end stop (penetration is sub-millimetre).
    v1 = max(p.dead_volume_piston_m3 + p.area_piston_m2 * y, 0.05 * p.dead_volume_piston_m3)
    v2 = max(p.dead_volume_rod_side_m3 - p.area_rod_side_m2 * y, 0.05 * p.dead_volume_rod_side_m3)
    return v1, v2


def _valve_flows(
    u1: float, ps: float, p1: float, p2: float, p: PlantParams
) -> tuple[float, float, float, float, float, float]:
    """PDV flows and losses: (Q1, Q2, Qs, Qr, throttle_in, throttle_out).

    Q1 flows into chamber 1, Q2 out of chamber 2 (paper eqs 2-4). Qs leaves the supply port,
    Qr enters the tank port.
    """
    k_u = p.valve_gain * u1
    pr = p.tank_pressure_pa
    dpt = p.orifice_transition_pa
    if u1 >= 0.0:
        q1 = orifice_flow(k_u, ps - p1, dpt)
        q2 = orifice_flow(k_u, p2 - pr, dpt)
        return q1, q2, q1, q2, (ps - p1) * q1, (p2 - pr) * q2
    q1 = orifice_flow(k_u, p1 - pr, dpt)
    q2 = orifice_flow(k_u, ps - p2, dpt)
    return q1, q2, -q2, -q1, (ps - p2) * (-q2), (p1 - pr) * (-q1)


def _pump_terms(ps: float, qs: float, p: PlantParams) -> tuple[float, float]:
    spare = p.pump_flow_m3ps - qs
    if spare >= 0.0:
        return ps * spare, 0.0
    return 0.0, -ps * spare


# --------------------------------------------------------------------------- physical model


def physical_rhs(t: float, x: Sequence[float], u: Input, p: PlantParams) -> tuple[State, State]:
    """Physical model: derivative of (y, v, p1, p2, ps) and the power terms.

    Written flat (helpers inlined, parameters read once) because it is the innermost loop of
    every simulation: it runs four times per RK4 sub-step.
    """
    y, v, p1, p2, ps_state = x[0], x[1], x[2], x[3], x[4]
    u1 = u[0]
    tau = p.prv_time_constant_s
    if tau > 0.0:
        ps = ps_state
        dps = (p.supply_pressure_command_pa(u[1]) - ps) / tau
    else:
        ps = p.supply_pressure_command_pa(u[1])
        dps = 0.0
    a1, a2, m = p.area_piston_m2, p.area_rod_side_m2, p.mass_kg
    dist = p.disturbance
    d1 = dist.d1_amp_mps2 * math.sin(dist.d1_omega_radps * t)
    big_d1 = m * dist.d2_amp_mps3 * math.sin(dist.d2_omega_radps * t) / (a1 + a2)  # D1 = -D2
    # PDV (eqs 2-4), regularised orifices: Q1 into chamber 1, Q2 out of chamber 2
    k_u = p.valve_gain * u1
    pr = p.tank_pressure_pa
    dpt2 = p.orifice_transition_pa * p.orifice_transition_pa
    if u1 >= 0.0:
        dpa = ps - p1
        dpb = p2 - pr
        q1 = k_u * dpa / math.sqrt(math.sqrt(dpa * dpa + dpt2))
        q2 = k_u * dpb / math.sqrt(math.sqrt(dpb * dpb + dpt2))
        qs, qr, th_in, th_out = q1, q2, dpa * q1, dpb * q2
    else:
        dpa = p1 - pr
        dpb = ps - p2
        q1 = k_u * dpa / math.sqrt(math.sqrt(dpa * dpa + dpt2))
        q2 = k_u * dpb / math.sqrt(math.sqrt(dpb * dpb + dpt2))
        qs, qr, th_in, th_out = -q2, -q1, -dpb * q2, -dpa * q1
    # end stops: a spring-damper that only pushes
    if y > p.stroke_max_m:
        f_stop = min(0.0, -p.end_stop_stiffness_npm * (y - p.stroke_max_m) - p.end_stop_damping_nspm * v)
    elif y < p.stroke_min_m:
        f_stop = max(0.0, p.end_stop_stiffness_npm * (p.stroke_min_m - y) - p.end_stop_damping_nspm * v)
    else:
        f_stop = 0.0
    f_hyd = p1 * a1 - p2 * a2
    b = p.damping_nspm
    dv = (f_hyd - b * v + f_stop) / m + d1
    v01, v02 = p.dead_volume_piston_m3, p.dead_volume_rod_side_m3
    vol1 = max(v01 + a1 * y, 0.05 * v01)  # guard inside an end stop (sub-mm penetration)
    vol2 = max(v02 - a2 * y, 0.05 * v02)
    be = p.bulk_modulus_pa
    leak = p.leakage_m5_per_ns * (p1 - p2)
    dp1 = be / vol1 * (q1 - a1 * v - leak) + big_d1
    dp2 = be / vol2 * (-q2 + a2 * v + leak) - big_d1
    pmin = p.min_pressure_pa
    if p1 <= pmin and dp1 < 0.0:
        dp1 = 0.0
    if p2 <= pmin and dp2 < 0.0:
        dp2 = 0.0
    spare = p.pump_flow_m3ps - qs
    overflow, deficit = (ps * spare, 0.0) if spare >= 0.0 else (0.0, -ps * spare)
    powers = (
        ps,
        ps * p.pump_flow_m3ps,
        ps * qs - pr * qr,
        th_in,
        th_out,
        p1 * q1 - p2 * q2,
        f_hyd * v,
        leak * (p1 - p2),
        p1 * vol1 / be * (dp1 - big_d1) + p2 * vol2 / be * (dp2 + big_d1),
        b * v * v,
        -m * d1 * v,
        -f_stop * v,
        overflow,
        deficit,
        qs,
    )
    return (v, dv, dp1, dp2, dps), powers


def physical_project(x: Sequence[float], u: Input, p: PlantParams) -> State:
    """Constraints after a step: cavitation floor, algebraic ps for the static PRV."""
    pmin = p.min_pressure_pa
    ps = x[4] if p.prv_time_constant_s > 0.0 else p.supply_pressure_command_pa(u[1])
    return (x[0], x[1], max(x[2], pmin), max(x[3], pmin), ps)


def physical_pressures(x: Sequence[float], u: Input, p: PlantParams) -> tuple[float, float, float]:
    """(p1, p2, ps) in Pa."""
    return x[2], x[3], supply_pressure_pa(x, u, p)


def physical_initial_state(p: PlantParams, ps0_pa: float, y0_m: float = 0.0) -> State:
    """At rest, pressures balanced per eq 8 with pL = 0 (no net force)."""
    p1, p2 = p.balanced_pressures_pa(ps0_pa)
    return (y0_m, 0.0, p1, p2, ps0_pa)


# --------------------------------------------------------------------------- reduced model


def g_functions(y: float, p: PlantParams) -> tuple[float, float]:
    """(A1/V1 + A2/V2, A1^2/V1 + A2^2/V2): the geometry in g1, g2, g3 (paper eq 11)."""
    vol1, vol2 = _volumes(y, p)
    a1, a2 = p.area_piston_m2, p.area_rod_side_m2
    return a1 / vol1 + a2 / vol2, a1 * a1 / vol1 + a2 * a2 / vol2


def reduced_pressures(x: Sequence[float], u: Input, p: PlantParams) -> tuple[float, float, float]:
    """(p1, p2, ps) from eq 8: p1 = (n ps + pL)/(1+n), p2 = (ps - pL)/(1+n), pL = m x3/A1."""
    ps = supply_pressure_pa(x, u, p)
    n = p.area_ratio
    p_load = p.mass_kg * x[2] / p.area_piston_m2
    return (n * ps + p_load) / (1.0 + n), (ps - p_load) / (1.0 + n), ps


def reduced_rhs(t: float, x: Sequence[float], u: Input, p: PlantParams) -> tuple[State, State]:
    """Reduced model (paper eqs 10-11, /A1 typo removed): derivative of (y, v, x3, ps)."""
    y, v, x3, ps_state = x[0], x[1], x[2], x[3]
    u1 = u[0]
    p1, p2, ps = reduced_pressures(x, u, p)
    a1, a2, m = p.area_piston_m2, p.area_rod_side_m2, p.mass_kg
    n = p.area_ratio
    dist = p.disturbance
    d1 = dist.d1(t)
    ga, gb = g_functions(y, p)
    be = p.bulk_modulus_pa
    g2 = be / m * gb
    g3 = be * p.leakage_m5_per_ns / m * ga
    # eq 8 makes the two orifice drops equal: Q1 = Q2 = kt u1 R, R from the active metering edge.
    q1, q2, qs, qr, th_in, th_out = _valve_flows(u1, ps, p1, p2, p)
    g1u = be / m * ga * q1  # g1*u1 with the regularised orifice, = kt be R u1/m (A1/V1 + A2/V2)
    phi2 = -g2 * v - g3 * (2.0 * m * x3 / ((1.0 + n) * a1) + (n - 1.0) * ps / (1.0 + n))
    f_stop = _end_stop_force(y, v, p)
    dv = -p.damping_nspm / m * v + x3 + f_stop / m + d1
    dx3 = g1u + phi2 + dist.d2(t)
    f_hyd = p1 * a1 - p2 * a2
    overflow, deficit = _pump_terms(ps, qs, p)
    leak = p.leakage_m5_per_ns * (p1 - p2)
    powers = (
        ps,
        ps * p.pump_flow_m3ps,
        ps * qs - p.tank_pressure_pa * qr,
        th_in,
        th_out,
        p1 * q1 - p2 * q2,
        f_hyd * v,
        leak * (p1 - p2),
        math.nan,  # compression is not defined: eq 8 replaces chamber continuity
        p.damping_nspm * v * v,
        -m * d1 * v,
        -f_stop * v,
        overflow,
        deficit,
        qs,
    )
    return (v, dv, dx3, _prv_rate(ps_state, u, p)), powers


def reduced_project(x: Sequence[float], u: Input, p: PlantParams) -> State:
    """Static PRV: ps algebraic. Load pressure kept where both chambers stay >= min pressure."""
    ps = x[3] if p.prv_time_constant_s > 0.0 else p.supply_pressure_command_pa(u[1])
    n = p.area_ratio
    pmin = p.min_pressure_pa
    # p1 >= pmin <=> pL >= (1+n) pmin - n ps ; p2 >= pmin <=> pL <= ps - (1+n) pmin
    lo = (1.0 + n) * pmin - n * ps
    hi = ps - (1.0 + n) * pmin
    x3 = x[2]
    if lo <= hi:
        scale = p.area_piston_m2 / p.mass_kg
        x3 = min(max(x3, lo * scale), hi * scale)
    return (x[0], x[1], x3, ps)


def reduced_initial_state(p: PlantParams, ps0_pa: float, y0_m: float = 0.0) -> State:
    return (y0_m, 0.0, 0.0, ps0_pa)


# --------------------------------------------------------------------------- model registry


@dataclass(frozen=True)
class PlantModel:
    """One plant model: its right-hand side, constraints, outputs and initial state."""

    name: str
    state_names: tuple[str, ...]
    rhs: Rhs
    project: Callable[[Sequence[float], Input, PlantParams], State]
    pressures: Callable[[Sequence[float], Input, PlantParams], tuple[float, float, float]]
    initial_state: Callable[..., State]

    def derivatives(self, t: float, x: Sequence[float], u: Input, params: PlantParams) -> State:
        """dx/dt at (t, x, u): the python-control style ``updfcn``."""
        return self.rhs(t, x, u, params)[0]


PHYSICAL = PlantModel(
    name="physical",
    state_names=("position_m", "velocity_mps", "p1_pa", "p2_pa", "ps_pa"),
    rhs=physical_rhs,
    project=physical_project,
    pressures=physical_pressures,
    initial_state=physical_initial_state,
)
REDUCED = PlantModel(
    name="reduced",
    state_names=("position_m", "velocity_mps", "x3_mps2", "ps_pa"),
    rhs=reduced_rhs,
    project=reduced_project,
    pressures=reduced_pressures,
    initial_state=reduced_initial_state,
)
MODELS = {m.name: m for m in (PHYSICAL, REDUCED)}


def derivatives(t: float, x: Sequence[float], u: Input, params: PlantParams) -> State:
    """dx/dt of the physical model (the default plant)."""
    return physical_rhs(t, x, u, params)[0]
