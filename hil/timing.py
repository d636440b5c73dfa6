"""Timing and bus figures of a run over CAN, from what the emulator and the controller recorded.

All times are CLOCK_MONOTONIC nanoseconds, which on Linux are the same clock in every process
of a host, so sensor-to-command latency is a difference of two processes' stamps.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hil.bus import BusConfig
from hil.sim import Scenario

PERCENTILES = {"p50": 50.0, "p90": 90.0, "p99": 99.0, "p999": 99.9}
E2E_KEYS = (
    "rejected_wrong_crc",
    "e2e_wrong_sequence",
    "e2e_repeated",
    "rejected_wrong_dlc",
    "rejected_out_of_range",
    "rejected_unknown_id",
)


def stats_us(values_ns: np.ndarray) -> dict[str, float | None]:
    """p50/p90/p99/p99.9/max (and mean, count) in microseconds."""
    v = np.asarray(values_ns, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {**dict.fromkeys(PERCENTILES), "max": None, "mean": None, "count": 0}
    out: dict[str, float | None] = {
        k: float(np.percentile(v, q)) / 1e3 for k, q in PERCENTILES.items()
    }
    out["max"] = float(np.max(v)) / 1e3
    out["mean"] = float(np.mean(v)) / 1e3
    out["count"] = int(v.size)
    return out


def timing_section(
    plant: dict[str, np.ndarray],
    ctrl: dict[str, np.ndarray],
    pres: dict[str, Any],
    scenario: Scenario,
) -> dict[str, Any]:
    """Per-cycle timing from both records, aligned by sample.

    period_error: |interval between consecutive sensor frames - period| (skipped samples excluded)
    lateness: sensor frame send time - its absolute deadline
    latency: sensor frame sent (emulator) -> command sent (controller): sensor-to-command
    round_trip: sensor frame sent -> command received, both at the emulator
    """
    n = len(plant["t_s"])
    period_ns = 1e9 / scenario.rate_hz
    tx = plant["sensor_tx_ns"].astype(float)
    tx[tx == 0] = np.nan  # skipped samples were never sent
    rx = plant["cmd_rx_ns"].astype(float)
    answered = plant["answered"].astype(bool)
    round_trip = np.where(answered & (rx > 0), rx - tx, np.nan)
    k = ctrl["k"].astype(int)
    ok = (k >= 0) & (k < n)
    ctrl_rx = np.full(n, np.nan)
    ctrl_tx = np.full(n, np.nan)
    ctrl_rx[k[ok]] = ctrl["rx_ns"][ok]
    ctrl_tx[k[ok]] = np.where(ctrl["tx_ns"][ok] > 0, ctrl["tx_ns"][ok], np.nan)
    deadline = plant["deadline_ns"].astype(float) if "deadline_ns" in plant else np.full(n, np.nan)
    counters = pres.get("counters", {})
    return {
        "samples": n,
        "rate_hz": scenario.rate_hz,
        "missed_samples": int(np.count_nonzero(~answered)),
        "late_commands": int(counters.get("late_commands", 0)),
        "skipped_samples": int(counters.get("skipped_samples", 0)),
        "overruns": int(counters.get("overruns", 0)),
        "period_error_us": stats_us(np.abs(np.diff(tx) - period_ns)),
        "lateness_us": stats_us(tx - deadline),
        "latency_us": stats_us(ctrl_tx - tx),
        "round_trip_us": stats_us(round_trip),
        "sensor_to_controller_us": stats_us(ctrl_rx - tx),
        "controller_to_plant_us": stats_us(rx - ctrl_tx),
        "controller_compute_us": stats_us(ctrl["controller_compute_ns"]),
        "plant_compute_us": stats_us(plant["plant_compute_ns"]),
    }


def bus_section(
    cfg: BusConfig, pres: dict[str, Any], cres: dict[str, Any], scenario: Scenario
) -> dict[str, Any]:
    """Frames, exact bus load against the configured bitrate, E2E error counts, the log."""
    b = pres.get("bus", {})
    bits = int(b.get("bits_tx", 0)) + int(b.get("bits_rx", 0))
    duration = pres.get("samples", 0) / scenario.rate_hz or 1.0
    e2e = {
        key: int(pres.get("counters", {}).get(key, 0)) + int(cres.get("counters", {}).get(key, 0))
        for key in E2E_KEYS
    }
    return {
        "interface": cfg.interface,
        "channel": cfg.channel,
        "bitrate": cfg.bitrate,
        "frames": int(b.get("frames_tx", 0)) + int(b.get("frames_rx", 0)),
        "frames_by_id": b.get("frames_by_id", {}),
        "bits": bits,
        "load_pct": 100.0 * bits / (duration * cfg.bitrate),
        "e2e_errors": sum(e2e.values()),
        "e2e_detail": e2e,
        "log": pres.get("log"),
    }


def format_bus(summary: dict[str, Any]) -> str:
    lines = []
    for name, c in summary["controllers"].items():
        b, t = c.get("bus", {}), c.get("timing", {})
        lat = t.get("round_trip_us", {})
        lines.append(
            f"{name:<8} bus {b.get('interface')}:{b.get('channel')} frames {b.get('frames')} "
            f"load {b.get('load_pct', 0):.1f} % of {b.get('bitrate', 0) / 1e6:g} Mbit/s, "
            f"E2E errors {b.get('e2e_errors')}, samples {t.get('samples')}, missed "
            f"{t.get('missed_samples')}, late {t.get('late_commands')}, round trip p50/p99 "
            f"{_f(lat.get('p50'))}/{_f(lat.get('p99'))} us; log {b.get('log')}"
        )
    return "\n".join(lines)


def _f(v: float | None) -> str:
    return "-" if v is None else f"{v:.0f}"
