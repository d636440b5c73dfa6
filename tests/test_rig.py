"""The rig's dynamics (spool, PRV lag and rate, transport delay, sensor) against their analytic
forms, and the rig-aware controllers against the paper's design (docs/rig-compensation.md)."""

import dataclasses
import math

import numpy as np
import pytest

from controller import ControllerConfig
from hil.analysis.sim import simulate
from hil.core.scenario import Scenario
from hil.nodes.plant import PlantEmulator
from hil.wire.codec import Codec
from hil.wire.frames import Mode, ValveCommand, encode_command
from hil.wire.profile import load_profile
from plant_emulator import PHYSICAL, IntegratorSettings, PlantParams, advance
from plant_emulator.kernels import sample_gauss, sensor_reading
from plant_emulator.params import BAR, NO_DISTURBANCE, RigParams

QUIET = PlantParams(disturbance=NO_DISTURBANCE)
U2_50 = 50 * BAR / QUIET.prv_gain_pa_per_v


def _spool_response(p: PlantParams, u1: float, times: list[float]) -> list[float]:
    x = PHYSICAL.initial_state(p, 50 * BAR)
    out, t = [], 0.0
    for target in times:
        x = advance(PHYSICAL, t, x, (u1, U2_50), p, target - t, IntegratorSettings())
        t = target
        out.append(x[5])
    return out


def test_spool_step_follows_the_second_order_response() -> None:
    fn, zeta = 80.0, 0.7
    p = dataclasses.replace(QUIET, spool_bandwidth_hz=fn, spool_damping=zeta)
    wn = 2 * math.pi * fn
    wd = wn * math.sqrt(1 - zeta**2)
    times = [0.5e-3, 1e-3, 2e-3, 4e-3, 8e-3, 20e-3]
    got = _spool_response(p, 2.0, times)
    for t, xs in zip(times, got, strict=True):
        exact = 2.0 * (
            1 - math.exp(-zeta * wn * t) * (math.cos(wd * t) + zeta / math.sqrt(1 - zeta**2) * math.sin(wd * t))
        )  # fmt: skip
        assert xs == pytest.approx(exact, rel=1e-5, abs=1e-9), t


def test_spool_rate_limit_bounds_the_slope() -> None:
    p = dataclasses.replace(
        QUIET, spool_bandwidth_hz=200.0, spool_damping=0.7, spool_rate_limit_v_per_s=1000.0
    )
    got = _spool_response(p, 10.0, [1e-3, 2e-3, 5e-3])
    assert 0.9 < got[0] < 1.0  # at most 1000 V/s (200 Hz alone would be ~5 V by now)
    assert got[1] - got[0] == pytest.approx(1.0, rel=1e-6)  # then exactly at the limit
    assert got[2] - got[1] == pytest.approx(3.0, rel=1e-6)


def test_deadband_stops_flow_inside_it() -> None:
    p = dataclasses.replace(QUIET, spool_deadband_v=0.5, leakage_m5_per_ns=0.0)
    x0 = PHYSICAL.initial_state(p, 50 * BAR)
    inside = advance(PHYSICAL, 0.0, x0, (0.4, U2_50), p, 0.05, IntegratorSettings())
    outside = advance(PHYSICAL, 0.0, x0, (0.9, U2_50), p, 0.05, IntegratorSettings())
    assert abs(inside[0]) < 1e-9  # no opening, no motion
    assert outside[0] > 1e-4


def test_prv_lag_and_rate_limit() -> None:
    tau = 0.01
    p = dataclasses.replace(QUIET, prv_time_constant_s=tau)
    x = PHYSICAL.initial_state(p, 20 * BAR)
    x = advance(PHYSICAL, 0.0, x, (0.0, U2_50), p, tau, IntegratorSettings())
    assert x[4] == pytest.approx(50 * BAR + (20 - 50) * BAR * math.exp(-1.0), rel=1e-6)
    limited = dataclasses.replace(p, prv_rate_limit_pa_per_s=1e8)  # 1 bar/ms
    x = PHYSICAL.initial_state(limited, 20 * BAR)
    x = advance(PHYSICAL, 0.0, x, (0.0, U2_50), limited, 5e-3, IntegratorSettings())
    assert x[4] == pytest.approx(25 * BAR, rel=1e-6)  # 5 ms at 1 bar/ms, the lag not binding


def test_transport_delay_shifts_the_command_by_whole_samples() -> None:
    """The emulator applies a valid command two samples after the one it answers."""
    sc = Scenario(duration_s=0.02, rig=RigParams(u1_delay_samples=2, u2_delay_samples=2))
    codec = Codec(load_profile("default"))
    emu = PlantEmulator(sc, codec)
    tx = Codec(load_profile("default"))
    for k in range(8):
        emu.on_frame(encode_command(tx, ValveCommand(k, 0.1 * (k + 1), 2.0, Mode.ACTIVE))[0], 0.0)
        emu.advance(lockstep=True)
    u1 = emu.arrays()["u1_v"]
    assert u1[0] == 0.0 and u1[1] == 0.0  # the valve's initial, safe output
    np.testing.assert_allclose(u1[2:8], [0.1 * (k + 1) for k in range(6)])


def test_sensor_noise_is_a_function_of_seed_and_sample() -> None:
    draws = np.array([sample_gauss(7, k) for k in range(20000)])
    assert abs(draws.mean()) < 0.03 and draws.std() == pytest.approx(1.0, abs=0.03)
    assert sample_gauss(7, 123) == sample_gauss(7, 123) != sample_gauss(8, 123)
    y = sensor_reading(0.0123456, 5, 0.0, 1e-6, 0)
    assert y == pytest.approx(0.012346, abs=1e-12)


def _case(rig: RigParams, **valves: float) -> tuple[Scenario, ControllerConfig, ControllerConfig]:
    plant = dataclasses.replace(PlantParams(), **valves)
    sc = Scenario(rig=rig, plant=plant)  # the paper's 10 s: the delay's effect builds up late
    base = ControllerConfig(model=plant, rig=rig)
    return sc, base, dataclasses.replace(base, compensation=False)


def _max_err_mm(name: str, sc: Scenario, cfg: ControllerConfig) -> float:
    r = simulate(name, sc, cfg)
    return float(np.max(np.abs(r.series["error_m"][r.window_mask()]))) * 1e3


@pytest.mark.parametrize("plant_model", ["reduced", "physical"])
def test_compensated_observer_is_unbiased_under_a_known_delay(plant_model: str) -> None:
    """Two samples of delay: the paper's observer feeds its model the command it sent, and its
    estimates are off (velocity, the observable x3 + d1, and x4, which absorbs
    g1 (u_sent - u_acting)); the compensated one feeds what acted and converges."""
    rig = RigParams(u1_delay_samples=2, u2_delay_samples=2)
    sc = Scenario(rig=rig, plant_model=plant_model)
    err = {}
    for comp in (True, False):
        s = simulate("ofdc", sc, ControllerConfig(rig=rig, compensation=comp)).series
        w = s["t_s"] >= 2.0
        true_sum = s["x3_mps2"][w] + s["d1_mps2"][w]
        err[comp] = {
            "v": float(np.sqrt(np.mean((s["x2_hat_mps"][w] - s["v_mps"][w]) ** 2))),
            "sum": float(np.sqrt(np.mean((s["x3_hat_mps2"][w] + s["d1_hat_mps2"][w] - true_sum) ** 2))),
            "x4": float(np.sqrt(np.mean((s["x4_hat_mps3"][w] - s["lumped_x4_mps3"][w]) ** 2))),
        }  # fmt: skip
    assert err[True]["v"] < 0.01 * err[False]["v"], err
    assert err[True]["sum"] < 0.01 * err[False]["sum"], err
    if plant_model == "reduced":  # the observer's own model: the lumped x4 is exact there
        assert err[True]["x4"] < 0.05 * err[False]["x4"], err


@pytest.mark.parametrize(
    ("rig", "valves"),
    [
        (RigParams(u1_delay_samples=1, u2_delay_samples=1), {}),
        (RigParams(), {"spool_bandwidth_hz": 80.0}),
        (RigParams(u1_delay_samples=1, u2_delay_samples=1), {"prv_time_constant_s": 0.01}),
    ],
)
def test_compensated_ofdesc_holds_a_tenth_of_a_millimetre(
    rig: RigParams, valves: dict[str, float]
) -> None:
    sc, comp, paper = _case(rig, **valves)
    assert _max_err_mm("ofdesc", sc, comp) <= 0.1
    assert _max_err_mm("ofdesc", sc, paper) > 0.1  # the paper's design does not, here


def test_on_an_ideal_rig_the_compensated_variant_is_the_paper_design() -> None:
    sc = Scenario(duration_s=1.0)
    a = simulate("ofdesc", sc, ControllerConfig(compensation=True)).series
    b = simulate("ofdesc", sc, ControllerConfig(compensation=False)).series
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)
