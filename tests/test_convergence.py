"""Numerical convergence: halving the integrator step and the orifice's laminar band moves
max |e|, RMS e and every energy term by less than 1 %."""

import dataclasses

import pytest

from hil.analysis.report import controller_metrics
from hil.analysis.sim import simulate
from hil.core.scenario import Scenario
from plant_emulator import IntegratorSettings, PlantParams

pytestmark = pytest.mark.slow

BASE = Scenario(duration_s=4.0)  # metric window [2, 4] s: one full period of the sine and more
ENERGIES = ("supply", "drawn", "throttle_in", "throttle_out", "cylinder", "mechanical")


def _fine(sc: Scenario) -> Scenario:
    return dataclasses.replace(
        sc,
        integrator=IntegratorSettings(sc.integrator.max_step_s / 2),
        plant=dataclasses.replace(
            sc.plant, orifice_transition_pa=sc.plant.orifice_transition_pa / 2
        ),
    )


@pytest.mark.parametrize("name", ["pid", "ofdc", "ofdesc"])
def test_halving_step_and_band_changes_results_below_one_percent(name: str) -> None:
    base = controller_metrics(simulate(name, BASE))
    fine = controller_metrics(simulate(name, _fine(BASE)))
    for key in ("max_abs_error_mm", "rms_error_mm"):
        assert fine[key] == pytest.approx(base[key], rel=0.01), key
    for key in ENERGIES:
        assert fine["energy_kj"][key] == pytest.approx(base["energy_kj"][key], rel=0.01), key


def test_defaults_are_what_the_test_checks() -> None:
    assert PlantParams().orifice_transition_pa == 2.5e4
    assert IntegratorSettings().max_step_s == 1e-4
