"""The campaign's judgement, on synthetic records (the campaign itself runs in real time)."""

import json
from pathlib import Path

import numpy as np

from hil.campaign import SCENARIOS, _actuated_invalid, _safe_state, evaluate
from hil.codec import Codec, load_profile
from hil.frames import ValveCommand, encode_command
from hil.sim import Scenario

BY_NAME = {s.name: s for s in SCENARIOS}


def _plant_json(actuated, events, counters=None, first_seen=None) -> dict:  # type: ignore[no-untyped-def]
    return {
        "actuated": actuated,
        "events": events,
        "counters": counters or {},
        "first_seen": first_seen or {},
        "profile": "default",
        "safety": {"max_command_age": 3},
        "missed_samples": 0,
    }


def test_the_campaign_covers_the_required_faults() -> None:
    required = {
        "loss_1pct",
        "loss_10pct",
        "loss_burst",
        "crc_corrupt",
        "repeated_counter",
        "out_of_order",
        "delay_5ms",
        "delay_50ms",
        "sensor_freeze",
        "controller_kill",
        "emulator_kill",
    }
    assert required <= set(BY_NAME)


def test_invalid_actuation_counts_corrupted_reordered_and_too_old_frames() -> None:
    tx = Codec(load_profile("default"))
    ok = encode_command(tx, ValveCommand(10, 1.0, 2.0))[0]
    old = encode_command(tx, ValveCommand(5, 1.0, 2.0))[0]  # acted on at k = 12: 7 samples old
    corrupt = encode_command(tx, ValveCommand(11, 1.0, 2.0))[0]
    plant = _plant_json(
        [(10, 0x110, ok.data.hex()), (12, 0x110, old.data.hex()), (11, 0x110, corrupt.data.hex())],
        [],
    )
    report = {"bad_frames": [("corrupt", 0x110, corrupt.data.hex())]}
    assert _actuated_invalid(plant, [report]) == 2
    assert _actuated_invalid(_plant_json([(10, 0x110, ok.data.hex())], []), [report]) == 0


def test_safe_state_time_is_measured_from_the_last_valid_command(tmp_path: Path) -> None:
    sc = BY_NAME["controller_kill"]
    plant = _plant_json(
        [(k, 0x110, "00") for k in range(1990, 2001)],
        [[1.5, "valve HOLD -> ACTIVE"], [2.010, "watchdog: no valid command"]],
    )
    safe, ms, limit = _safe_state(sc, tmp_path, plant, None, 2.0, 1e-3)
    assert safe is True and ms == 10.0 and limit == 11.0
    late = _plant_json(
        [(k, 0x110, "00") for k in range(1990, 2001)], [[2.030, "watchdog: no valid command"]]
    )
    assert _safe_state(sc, tmp_path, late, None, 2.0, 1e-3)[1] == 30.0  # over the limit


def test_evaluate_fails_a_timeout_fault_without_safe_state(tmp_path: Path) -> None:
    (tmp_path / "plant.json").write_text(json.dumps(_plant_json([], [])))
    (tmp_path / "controller.json").write_text(
        json.dumps({"events": [], "counters": {}, "first_seen": {}})
    )
    n = 100
    cols = {c: np.zeros(n) for c in ("t_s", "y_m", "p1_pa", "p2_pa")}
    cols["t_s"] = np.arange(n) * 1e-3
    np.savez(tmp_path / "plant.npz", **cols)
    row = evaluate(BY_NAME["controller_kill"], tmp_path, Scenario(duration_s=0.1), 1e-3)
    assert row["detected"] is False and row["safe_state_reached"] is False
    assert row["verdict"] == "fail"
    assert row["end_stop_contact"] is False and row["max_pressure_bar"] == 0.0
