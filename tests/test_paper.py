"""The paper's claims, reproduced on the full 10 s scenario (the issue's must-show items)."""

import pytest

from controller import CONTROLLER_NAMES
from hil.analysis.report import build_summary
from hil.analysis.sim import simulate
from hil.core.scenario import Scenario
from plant_emulator.params import BAR, LPM

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def physical_default():  # type: ignore[no-untyped-def]
    sc = Scenario()  # physical plant, default 1 kHz, 10 s
    return build_summary([simulate(n, sc) for n in CONTROLLER_NAMES], {})


def test_tracking_on_physical_plant_at_default_rate(physical_default) -> None:  # type: ignore[no-untyped-def]
    c = physical_default["controllers"]
    err = {n: c[n]["max_abs_error_mm"] for n in c}
    assert err["OFDC"] <= 0.1 and err["OFDESC"] <= 0.1  # paper: both stable at 0.1 mm
    assert err["PID"] > err["SMC"] > err["OFC"] >= err["OFDC"]  # the paper's ranking
    assert 1.5 <= err["PID"] <= 3.0  # paper: "about 2 mm"


def test_energy_balances_close(physical_default) -> None:  # type: ignore[no-untyped-def]
    for name, c in physical_default["controllers"].items():
        bal = c["energy_balance"]
        assert c["energy_balance_residual"] < 0.01, name
        assert bal["mechanical_residual"] < 0.01, name
        assert bal["cylinder_residual"] < 0.01, name
        # with the paper's 5 L/min pump the valve draws more than the pump delivers: flagged
        assert c["pump"]["supply_deficit"], name
        assert c["energy_kj"]["drawn"] > c["energy_kj"]["supply"], name


@pytest.fixture(scope="module")
def reduced_10khz():  # type: ignore[no-untyped-def]
    sc = Scenario(plant_model="reduced", rate_hz=10_000.0)
    return build_summary([simulate(n, sc) for n in ("ofdc", "ofdesc")], {})


def test_supply_energy_on_reduced_plant_at_10khz(reduced_10khz) -> None:  # type: ignore[no-untyped-def]
    c = reduced_10khz["controllers"]
    expected_ofdc = 50 * BAR * 5 * LPM * 10.0 / 1e3  # 4.1667 kJ
    assert c["OFDC"]["energy_kj"]["supply"] == pytest.approx(4.17, rel=0.01)
    assert c["OFDC"]["energy_kj"]["supply"] == pytest.approx(expected_ofdc, rel=1e-6)
    assert c["OFDESC"]["energy_kj"]["supply"] == pytest.approx(1.9, abs=0.1)  # paper: 1.9 kJ
    saving = reduced_10khz["comparison"]["ofdesc_saving_vs_ofdc_pct"]["supply_paper_style"]
    assert saving == pytest.approx(54.0, abs=3.0)  # paper: 54 %
    for name in ("OFDC", "OFDESC"):
        assert c[name]["energy_balance_residual"] < 0.01
