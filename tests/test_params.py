"""Bad parameters are rejected with errors that name the offending field."""

import math

import pytest

from controller import (
    BacksteppingGains,
    ObserverParams,
    PidGains,
    SmcGains,
    SupplyPressureParams,
    make_controller,
    parse_trajectory,
)
from controller.controllers import ControllerConfig
from hil.core.scenario import Scenario
from plant_emulator import DisturbanceParams, IntegratorSettings, ParameterError, PlantParams


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("mass_kg", -80.0),
        ("mass_kg", 0.0),
        ("area_piston_m2", 0.0),
        ("area_rod_side_m2", 0.0),
        ("bulk_modulus_pa", math.nan),
        ("valve_gain", math.inf),
        ("damping_nspm", -1.0),
        ("leakage_m5_per_ns", -1e-13),
        ("dead_volume_piston_m3", 0.0),
        ("prv_time_constant_s", -0.1),
        ("pump_flow_m3ps", 0.0),
        ("orifice_transition_pa", 0.0),
    ],
)
def test_plant_params_reject_bad_values(field: str, value: float) -> None:
    with pytest.raises(ParameterError, match=field):
        PlantParams(**{field: value})


def test_stroke_must_keep_chambers_positive() -> None:
    with pytest.raises(ParameterError, match="chamber volume"):
        PlantParams(stroke_max_m=0.25)  # V02 - A2*0.25 < 0
    with pytest.raises(ParameterError, match="stroke"):
        PlantParams(stroke_min_m=0.1, stroke_max_m=0.05)


def test_u2_range_must_be_ordered() -> None:
    with pytest.raises(ParameterError, match="u2"):
        PlantParams(u2_min_v=5.0, u2_max_v=1.0)


def test_parameter_error_is_a_value_error_and_hil_error() -> None:
    from plant_emulator import HilError

    with pytest.raises(ValueError):
        PlantParams(mass_kg=-1.0)
    with pytest.raises(HilError):
        PlantParams(mass_kg=-1.0)


def test_disturbance_rejects_nan() -> None:
    with pytest.raises(ParameterError, match="d1_amp_mps2"):
        DisturbanceParams(d1_amp_mps2=math.nan)


@pytest.mark.parametrize(
    "factory",
    [
        lambda: PidGains(kp_v_per_m=-1.0),
        lambda: SmcGains(boundary_layer_mps2=0.0),
        lambda: SmcGains(k1_mps3=math.nan),
        lambda: BacksteppingGains(k3=-300.0),
        lambda: ObserverParams(epsilon=0.0),
        lambda: ObserverParams(discretisation="tustin-ish"),
        lambda: SupplyPressureParams(nominal_u1_v=0.0),
        lambda: IntegratorSettings(max_step_s=0.0),
        lambda: Scenario(rate_hz=0.0),
        lambda: Scenario(duration_s=math.nan),
        lambda: Scenario(plant_model="quantum"),
    ],
)
def test_controller_and_scenario_parameters_rejected(factory) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ParameterError):
        factory()


def test_unknown_controller_name() -> None:
    with pytest.raises(ParameterError, match="unknown controller"):
        make_controller("lqr", ControllerConfig(), parse_trajectory("sine"), 1e-3)


@pytest.mark.parametrize("spec", ["circle", "sine:amp=1", "p2p:duration_s=0", "sine:omega_radps=x"])
def test_bad_trajectory_specs(spec: str) -> None:
    with pytest.raises(ParameterError):
        parse_trajectory(spec)
