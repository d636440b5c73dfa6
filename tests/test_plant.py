"""Physics invariants of both plant models: equilibrium, flow signs, energy identities, limits."""

import dataclasses
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from plant_emulator import (
    NO_DISTURBANCE,
    PHYSICAL,
    POWER_TERMS,
    REDUCED,
    IntegratorSettings,
    PlantParams,
    advance,
)
from plant_emulator.model import POWER_INDEX, orifice_flow, physical_rhs
from plant_emulator.params import BAR

QUIET = PlantParams(disturbance=NO_DISTURBANCE)
U2_50BAR = 50 * BAR / QUIET.prv_gain_pa_per_v
P = POWER_INDEX


def test_equilibrium_at_rest_without_leakage() -> None:
    p = dataclasses.replace(QUIET, leakage_m5_per_ns=0.0)
    for model in (PHYSICAL, REDUCED):
        x0 = model.initial_state(p, 50 * BAR)
        dx = model.derivatives(0.3, x0, (0.0, U2_50BAR), p)
        assert all(abs(d) < 1e-9 for d in dx), (model.name, dx)
        x = advance(model, 0.0, x0, (0.0, U2_50BAR), p, 1.0, IntegratorSettings())
        assert x == pytest.approx(x0, abs=1e-9)


def test_balanced_pressures_give_zero_force() -> None:
    p1, p2 = QUIET.balanced_pressures_pa(50 * BAR)
    assert p1 * QUIET.area_piston_m2 == pytest.approx(p2 * QUIET.area_rod_side_m2, rel=1e-12)


@pytest.mark.parametrize("u1", [3.0, -3.0])
def test_flow_directions_and_signs(u1: float) -> None:
    x0 = PHYSICAL.initial_state(QUIET, 50 * BAR)
    (_, _, dp1, dp2, *_), w = physical_rhs(0.0, x0, (u1, U2_50BAR), QUIET)
    # Positive u1 connects supply to chamber 1 and chamber 2 to tank: p1 rises, p2 falls.
    assert math.copysign(1.0, dp1) == math.copysign(1.0, u1)
    assert math.copysign(1.0, dp2) == -math.copysign(1.0, u1)
    assert w[P["supply_flow"]] > 0.0  # the supply always delivers into the valve here
    assert w[P["throttle_in"]] > 0.0 and w[P["throttle_out"]] > 0.0
    x = advance(PHYSICAL, 0.0, x0, (u1, U2_50BAR), QUIET, 0.05, IntegratorSettings())
    assert math.copysign(1.0, x[1]) == math.copysign(1.0, u1)  # moves the right way
    assert math.copysign(1.0, x[0]) == math.copysign(1.0, u1)


def test_orifice_regularisation_tends_to_square_root_law() -> None:
    # relative deviation is 1 - (1 + (dp_t/dp)^2)^(-1/4) ~ (dp_t/dp)^2 / 4: < 0.25 % beyond 10 dp_t
    for dp in (2.5e5, 1e6, -4e6):
        exact = math.copysign(math.sqrt(abs(dp)), dp)
        assert orifice_flow(1.0, dp, 2.5e4) == pytest.approx(exact, rel=2.5e-3)
    assert orifice_flow(1.0, 0.0, 2.5e4) == 0.0
    # finite slope at zero: the laminar band
    slope = orifice_flow(1.0, 1.0, 2.5e4) / 1.0
    assert slope == pytest.approx(1.0 / math.sqrt(2.5e4), rel=1e-6)


pressures = st.floats(min_value=0.0, max_value=200 * BAR)


@settings(max_examples=300, deadline=None)
@given(
    y=st.floats(-0.14, 0.14),
    v=st.floats(-0.5, 0.5),
    p1=pressures,
    p2=pressures,
    u1=st.floats(-10.0, 10.0),
    u2=st.floats(0.0, 10.0),
    t=st.floats(0.0, 10.0),
)
def test_power_identities_hold_pointwise(y, v, p1, p2, u1, u2, t) -> None:  # type: ignore[no-untyped-def]
    x = (y, v, p1, p2, 0.0)
    _, w = physical_rhs(t, x, (u1, u2), PlantParams())
    drawn = w[P["drawn"]]
    parts = w[P["throttle_in"]] + w[P["throttle_out"]] + w[P["cylinder"]]
    assert drawn == pytest.approx(parts, rel=1e-9, abs=1e-6)
    # throttling dissipates, never generates
    assert w[P["throttle_in"]] >= 0.0 and w[P["throttle_out"]] >= 0.0
    # overflow and deficit are the two signs of ps (Qp - Qs)
    ps = w[P["supply_pressure"]]
    spare = ps * (PlantParams().pump_flow_m3ps - w[P["supply_flow"]])
    assert w[P["overflow"]] - w[P["deficit"]] == pytest.approx(spare, rel=1e-9, abs=1e-9)
    if p1 > 0.0 and p2 > 0.0:  # away from the cavitation clip the cylinder balance is exact
        cyl = w[P["mechanical"]] + w[P["leakage"]] + w[P["compression"]]
        assert w[P["cylinder"]] == pytest.approx(cyl, rel=1e-9, abs=1e-6)


def test_no_negative_pressure_under_violent_commands() -> None:
    p = PlantParams()
    x = PHYSICAL.initial_state(p, 50 * BAR)
    s = IntegratorSettings()
    lowest = math.inf
    for k in range(400):  # bang-bang at 10 Hz for 0.4 s
        u1 = 10.0 if (k // 50) % 2 == 0 else -10.0
        x = advance(PHYSICAL, k * 1e-3, x, (u1, 4.0), p, 1e-3, s)
        lowest = min(lowest, x[2], x[3])
        assert all(math.isfinite(v) for v in x)
    assert lowest >= p.min_pressure_pa


def test_end_stops_hold_the_piston() -> None:
    p = PlantParams()
    x = PHYSICAL.initial_state(p, 50 * BAR)
    energy = [0.0] * len(POWER_TERMS)
    x = advance(PHYSICAL, 0.0, x, (10.0, 5.0), p, 3.0, IntegratorSettings(), energy)
    assert p.stroke_max_m < x[0] < p.stroke_max_m + 1e-3  # sub-millimetre penetration
    assert abs(x[1]) < 1e-3  # at rest against the stop
    assert energy[P["end_stop"]] > 0.0  # the stop absorbed the impact
    x = advance(PHYSICAL, 3.0, x, (-10.0, 5.0), p, 3.0, IntegratorSettings())
    assert p.stroke_min_m - 1e-3 < x[0] < p.stroke_min_m


def test_prv_first_order_lag() -> None:
    tau = 0.02
    p = dataclasses.replace(QUIET, prv_time_constant_s=tau)
    x = PHYSICAL.initial_state(p, 20 * BAR)
    u2 = 40 * BAR / p.prv_gain_pa_per_v
    x = advance(PHYSICAL, 0.0, x, (0.0, u2), p, tau, IntegratorSettings())
    expected = 40 * BAR - 20 * BAR * math.exp(-1.0)
    assert x[4] == pytest.approx(expected, rel=1e-6)


def test_static_prv_saturates_u2() -> None:
    p = PlantParams()
    assert p.supply_pressure_command_pa(50.0) == p.prv_gain_pa_per_v * p.u2_max_v
    assert p.supply_pressure_command_pa(-3.0) == p.prv_gain_pa_per_v * p.u2_min_v


def test_reduced_model_matches_eq8_pressures() -> None:
    p = PlantParams()
    x = (0.0, 0.0, 5.0, 0.0)  # x3 = 5 m/s^2
    p1, p2, ps = REDUCED.pressures(x, (0.0, U2_50BAR), p)
    assert ps == pytest.approx(50 * BAR)
    assert (p1 * p.area_piston_m2 - p2 * p.area_rod_side_m2) / p.mass_kg == pytest.approx(5.0)
    assert p1 + p2 == pytest.approx(ps)  # eq 8: the chamber pressures always sum to ps


def test_mechanical_energy_balance_against_kinetic_energy() -> None:
    """Integrated powers against a state function: checks the integrator, not just algebra."""
    p = PlantParams()
    x0 = PHYSICAL.initial_state(p, 50 * BAR)
    energy = [0.0] * len(POWER_TERMS)
    x = x0
    for k in range(300):
        x = advance(
            PHYSICAL,
            k * 1e-3,
            x,
            (4.0 * math.sin(20 * k * 1e-3), U2_50BAR),
            p,
            1e-3,
            IntegratorSettings(),
            energy,
        )
    kinetic = 0.5 * p.mass_kg * (x[1] ** 2 - x0[1] ** 2)
    rhs = kinetic + energy[P["damping"]] + energy[P["load"]] + energy[P["end_stop"]]
    assert energy[P["mechanical"]] == pytest.approx(rhs, rel=1e-6)
