"""The floor's sender loop on a fake clock: what it counts as a round trip and as missed.

The floor is the yardstick of the loop's timing, so it must measure what the loop measures: the
round trip to the answer's *receive stamp* (the moment it was on the bus; the loop's emulator
stamps a command so), and an answer that was on the bus in time counts in time even if the
sender read it late. The real two-process floor is exercised in tests/test_interfaces.py.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import pytest

from hil.orchestration.jitter import combine_floors
from hil.rt import floor

US = 1_000


@dataclass
class FakeClock:
    now_ns: int = 10_000_000_000

    def monotonic_ns(self) -> int:
        return self.now_ns

    def sleep(self, s: float) -> None:
        self.now_ns += round(s * 1e9)


@dataclass
class FakeEcho:
    """A transport whose echo answers ping k on the bus ``stamp_after_us[k]`` after it was sent
    (then it is in the socket), and whose sender, if it waits for that answer, gets it only
    ``read_after_us[k]`` after the ping (a stall of the sender; None: no answer at all)."""

    clock: FakeClock
    stamp_after_us: dict[int, int]
    read_after_us: dict[int, int | None]
    stamp_ns: int = 0
    queue: list[tuple[int, int, int]] = field(default_factory=list)  # (readable, stamp, seq)

    def send(self, seq: int) -> None:
        now = self.clock.now_ns
        if seq >= floor.PROBE_BASE:  # hand-shake: answered at once
            self.queue.append((now, now, seq))
            return
        read = self.read_after_us.get(seq, 30)
        if read is not None:
            self.queue.append((now + read * US, now + self.stamp_after_us.get(seq, 30) * US, seq))

    def recv(self, timeout_s: float) -> int | None:
        self.queue.sort(key=lambda q: q[1])
        until = self.clock.now_ns + round(timeout_s * 1e9)
        if self.queue and self.queue[0][1] <= until:  # in the socket by then
            readable, stamp, seq = self.queue.pop(0)
            self.clock.now_ns = max(self.clock.now_ns, readable)
            self.stamp_ns = stamp
            return seq
        self.clock.now_ns = until
        return None

    def close(self) -> None:
        pass


@pytest.fixture
def clock(monkeypatch: pytest.MonkeyPatch) -> FakeClock:
    c = FakeClock()
    monkeypatch.setattr(time, "monotonic_ns", c.monotonic_ns)
    monkeypatch.setattr(time, "sleep", c.sleep)
    return c


def test_round_trip_is_to_the_receive_stamp_and_the_stamp_decides_in_time(
    clock: FakeClock,
) -> None:
    echo = FakeEcho(
        clock,
        # 0, 4: on the bus and read after 40 us; 1: on the bus after 50 us but read only
        # after 1.3 ms (the sender was descheduled): in time; 2: on the bus after 1.2 ms:
        # late (missed, answered late); 3: never answered
        stamp_after_us={0: 40, 1: 50, 2: 1200, 4: 40},
        read_after_us={0: 40, 1: 1300, 2: 1250, 3: None, 4: 40},
    )
    res = floor.run_sender(echo, 1000.0, 0.005, warmup_s=0.0)  # type: ignore[arg-type]
    assert res["samples"] == 5
    assert res["skipped_periods"] == 0
    # ping 1 was read late but was on the bus in time; 2 was late; 3 never came
    assert res["missed_samples"] == 2
    assert res["answered_late"] == 1
    assert res["unanswered"] == 1
    rt, read = res["round_trip_us"], res["read_round_trip_us"]
    assert rt["count"] == read["count"] == 4  # 0, 1, 2 (late, still counted in the tail), 4
    assert (rt["min"], rt["max"]) == (40.0, 1200.0)
    assert rt["p50"] == pytest.approx(45.0)  # of 40, 40, 50, 1200
    assert (read["min"], read["max"]) == (40.0, 1300.0)
    assert read["p50"] == pytest.approx(np.median([40, 40, 1250, 1300]))


def test_combined_floor_keeps_both_round_trips() -> None:
    def part(p50: float, read_p50: float) -> dict[str, object]:
        return {
            "interface": "hil_local",
            "channel": "c",
            "rate_hz": 1000.0,
            "duration_s": 5.0,
            "samples": 5000,
            "missed_samples": 3,
            "round_trip_us": {"p50": p50, "p99": 2 * p50},
            "read_round_trip_us": {"p50": read_p50, "p99": 2 * read_p50},
        }

    f = combine_floors([part(90.0, 140.0), part(110.0, 160.0)])
    assert f["round_trip_us"] == {"p50": 100.0, "p99": 200.0}
    assert f["read_round_trip_us"] == {"p50": 150.0, "p99": 300.0}
    assert (f["samples"], f["missed_samples"], f["duration_s"]) == (10000, 6, 10.0)


def test_the_floor_waits_as_the_loop_does_and_says_when_it_cannot() -> None:
    from hil.orchestration.jitter import floor_wait_for, format_table
    from hil.rt.floor import WAITS

    assert floor_wait_for("block") == "blocking"
    assert floor_wait_for("spin") == "busy"
    assert floor_wait_for("hybrid") == "blocking"  # the floor has no hybrid wait
    assert {floor_wait_for(w) for w in ("block", "hybrid", "spin")} <= set(WAITS)
    stats = {q: 1.0 for q in ("p50", "p90", "p99", "p999", "max")}
    run = {
        "samples": 100,
        "rate_hz": 1000.0,
        "missed_samples": 0,
        "late_commands": 0,
        "skipped_samples": 0,
        "overruns": 0,
        "bus_load_pct": 30.0,
        **{
            key: stats
            for key in (
                "period_error_us",
                "lateness_us",
                "latency_us",
                "round_trip_us",
                "controller_compute_us",
                "plant_compute_us",
                "controller_handling_us",
                "plant_handling_us",
            )
        },
    }
    fl = {
        "interface": "hil_local",
        "duration_s": 10.0,
        "samples": 100,
        "missed_samples": 0,
        "round_trip_us": {"p50": 1.0, "p99": 2.0, "max": 3.0},
        "wait_strategy": "blocking",
    }
    af = {
        "missed_fraction": 0.0,
        "floor_missed_fraction": 0.0,
        "round_trip_p50_excess_us": 0.0,
        "round_trip_p99_excess_us": 0.0,
    }
    same = format_table({"r": {**run, "against_floor": {**af, "same_wait_strategy": True}}}, fl)
    differ = format_table(
        {"r": {**run, "against_floor": {**af, "loop_wait": "hybrid", "same_wait_strategy": False}}},
        fl,
    )
    assert "not the same strategy" not in same
    assert "the loop waits 'hybrid', the floor 'blocking': not the same strategy" in differ
