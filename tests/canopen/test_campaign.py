"""The CANopen network's supervision faults as campaign rows (issue 13): each is detected and
the safe stop begins within the time the profile allows; measured in plant time on the fake
clock, so the verdicts do not depend on the host."""

from __future__ import annotations

import pytest

from hil.canopen.campaign import FAULTS, CanopenFault, format_table, main, run_fault
from hil.canopen.profile import load_network_profile


@pytest.fixture(scope="module")
def rows() -> dict[str, dict]:
    profile = load_network_profile()
    return {f.name: run_fault(f, profile) for f in FAULTS}


@pytest.mark.parametrize("name", [f.name for f in FAULTS])
def test_each_supervision_fault_is_detected_in_time_and_stopped_safely(
    rows: dict[str, dict], name: str
) -> None:
    r = rows[name]
    assert r["detected"], r["status"]
    assert r["detect_ms"] is not None and 0 < r["detect_ms"] <= r["limit_ms"], r
    assert r["safe_ms"] is not None and r["safe_ms"] >= r["detect_ms"]  # ended by NMT stop
    assert "ACTIVE" not in r["valves"], r["valves"]
    assert r["verdict"] == "pass"


def test_the_limits_are_the_profiles() -> None:
    p = load_network_profile()
    limits = {f.name: f.limit(p) for f in FAULTS}
    assert limits["node_loss"] == limits["sensor_tpdos_lost"] == p.timeouts.missing_tpdo_cycles + 2
    assert limits["rpdo_timeout"] == p.timeouts.rpdo_deadline_ms + 2
    assert limits["master_heartbeat_lost"] == p.heartbeat.device_consumer_timeout_ms + 2


def test_a_fault_that_is_not_there_fails_its_row() -> None:
    """The judgement can fail: nothing injected, so nothing is detected and nothing stopped."""
    nothing = CanopenFault("nothing", "no fault at all", "fault:", lambda p: 2.0)
    r = run_fault(nothing, duration_s=0.5, inject_at=200)
    assert r["status"] == "done" and not r["detected"] and r["detect_ms"] is None
    assert r["verdict"] == "fail"
    assert "nothing" in format_table([r]) and "fail" in format_table([r])


def test_the_command_line_writes_the_rows_and_exits_by_verdict(tmp_path) -> None:
    assert main(["--only", "sensor_alarm", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "campaign.json").exists()
    with pytest.raises(SystemExit):
        main(["--only", "no_such_fault", "--out", str(tmp_path)])
