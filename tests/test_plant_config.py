"""Plant parameters as configuration (issue 11): the emulated plant from a TOML file or scaled,
the controller's nominal model from its own file, and what each changes."""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import pytest

from hil.analysis.report import controller_metrics
from hil.analysis.sim import simulate
from hil.apps.scenario_options import scenario_from_args
from hil.cli import build_parser
from hil.core.config import (
    builtin_plant_path,
    load_plant_params,
    plant_params_from_mapping,
    plant_params_to_mapping,
    scaled,
)
from hil.core.scenario import Scenario
from plant_emulator.errors import ParameterError
from plant_emulator.params import PlantParams


def test_the_builtin_file_is_the_paper() -> None:
    assert load_plant_params("paper") == PlantParams()
    doc = tomllib.loads(builtin_plant_path("paper").read_text())
    assert plant_params_from_mapping(doc) == PlantParams()
    assert plant_params_from_mapping(plant_params_to_mapping(PlantParams())) == PlantParams()


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "rig.toml"
    path.write_text(text)
    return path


def test_a_file_changes_only_what_it_names(tmp_path: Path) -> None:
    p = load_plant_params(_write(tmp_path, "mass_kg = 40.0\n[disturbance]\nd1_amp_mps2 = 0.0\n"))
    assert p.mass_kg == 40.0 and p.disturbance.d1_amp_mps2 == 0.0
    paper = PlantParams()
    assert dataclasses.replace(p, mass_kg=paper.mass_kg, disturbance=paper.disturbance) == paper


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("mass = 40.0\n", "unknown key 'mass'"),
        ("mass_kg = 'heavy'\n", "must be a number"),
        ("mass_kg = nan\n", "mass"),
        ("mass_kg = -1.0\n", "mass"),
        ("mass_kg = 40.0\nmass_kg = 41.0\n", r"rig\.toml"),
    ],
)
def test_bad_files_are_refused_clearly(tmp_path: Path, text: str, match: str) -> None:
    with pytest.raises(ParameterError, match=match):
        load_plant_params(_write(tmp_path, text))


def test_missing_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ParameterError, match=r"nope\.toml"):
        load_plant_params(tmp_path / "nope.toml")


def test_scaled() -> None:
    p = scaled(PlantParams(), {"mass_kg": 1.2, "bulk_modulus_pa": 0.8})
    assert math.isclose(p.mass_kg, 1.2 * PlantParams().mass_kg)
    assert math.isclose(p.bulk_modulus_pa, 0.8 * PlantParams().bulk_modulus_pa)
    for bad in ({"mass": 1.2}, {"disturbance": 2.0}, {"mass_kg": math.inf}):
        with pytest.raises(ParameterError):
            scaled(PlantParams(), bad)


def _args(*argv: str) -> tuple[Scenario, object]:
    return scenario_from_args(build_parser("sim").parse_args(["sim", *argv]))


def test_plant_scale_changes_the_plant_not_the_controllers_model() -> None:
    scenario, config = _args("--plant-scale", "mass_kg=1.2", "--plant-scale=bulk_modulus_pa=0.8")
    assert math.isclose(scenario.plant.mass_kg, 1.2 * PlantParams().mass_kg)
    assert config.model == PlantParams()  # type: ignore[attr-defined]
    with pytest.raises(ParameterError, match="FIELD=FACTOR"):
        _args("--plant-scale", "mass_kg")


def test_nominal_plant_changes_the_controllers_model_only(tmp_path: Path) -> None:
    path = _write(tmp_path, "mass_kg = 40.0\n")
    scenario, config = _args("--nominal-plant", str(path))
    assert scenario.plant == PlantParams()
    assert config.model.mass_kg == 40.0  # type: ignore[attr-defined]


def test_the_controller_uses_its_nominal_model() -> None:
    """A mismatched plant tracks worse than the same plant with a matching nominal model, and
    both differ from the paper's run: the two files reach the two sides."""
    base_scn, base_cfg = _args("--duration-s", "3")
    heavy = scaled(PlantParams(), {"mass_kg": 3.0})
    mism = dataclasses.replace(base_scn, plant=heavy)
    matched_cfg = dataclasses.replace(base_cfg, model=heavy)  # type: ignore[type-var]
    e_paper = controller_metrics(simulate("ofdesc", base_scn, base_cfg))["max_abs_error_mm"]
    e_mism = controller_metrics(simulate("ofdesc", mism, base_cfg))["max_abs_error_mm"]
    e_match = controller_metrics(simulate("ofdesc", mism, matched_cfg))["max_abs_error_mm"]
    assert e_mism != e_paper
    assert e_match < e_mism
