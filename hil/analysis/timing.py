"""Timing and bus figures of a run over CAN, from what the emulator and the controller recorded.

All times are CLOCK_MONOTONIC nanoseconds, which on Linux are the same clock in every process
of a host, so sensor-to-command latency is a difference of two processes' stamps.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from hil.bus.config import BusConfig
from hil.core.scenario import Scenario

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
    """min/p50/p90/p99/p99.9/max, mean and count, in microseconds, of the finite values.

    Callers mask what is not a measurement (a sample without an answer has no round trip) with
    NaN before calling: a 0 stamp must never enter a difference."""
    v = np.asarray(values_ns, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"min": None, **dict.fromkeys(PERCENTILES), "max": None, "mean": None, "count": 0}
    out: dict[str, float | None] = {"min": float(np.min(v)) / 1e3}
    out.update({k: float(np.percentile(v, q)) / 1e3 for k, q in PERCENTILES.items()})
    out["max"] = float(np.max(v)) / 1e3
    out["mean"] = float(np.mean(v)) / 1e3
    out["count"] = int(v.size)
    return out


def _stamps(values: np.ndarray) -> np.ndarray:
    """Time stamps as floats with 0 (never happened) as NaN."""
    v = np.asarray(values, dtype=float).copy()
    v[v == 0] = np.nan
    return v


def timing_section(
    plant: dict[str, np.ndarray],
    ctrl: dict[str, np.ndarray],
    pres: dict[str, Any],
    scenario: Scenario,
    cres: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Per-cycle timing from both records, aligned by sample.

    period_error: |interval between consecutive sensor frames - period| (skipped samples excluded)
    lateness: sensor frame send time - its absolute deadline
    latency: sensor frame sent (emulator) -> command sent (controller): sensor-to-command
    round_trip: sensor frame sent -> command received, both at the emulator
    """
    n = len(plant["t_s"])
    period_ns = 1e9 / scenario.rate_hz
    tx = _stamps(plant["sensor_tx_ns"])  # skipped samples were never sent
    answered = plant["answered"].astype(bool)
    rx = np.where(answered, _stamps(plant["cmd_rx_ns"]), np.nan)  # only answers in time
    k = ctrl["k"].astype(int)
    ok = (k >= 0) & (k < n)
    ctrl_rx = np.full(n, np.nan)
    ctrl_tx = np.full(n, np.nan)
    ctrl_rx[k[ok]] = _stamps(ctrl["rx_ns"][ok])
    ctrl_tx[k[ok]] = _stamps(ctrl["tx_ns"][ok])
    deadline = _stamps(plant["deadline_ns"]) if "deadline_ns" in plant else np.full(n, np.nan)
    counters = pres.get("counters", {})
    compute = np.asarray(ctrl["controller_compute_ns"], dtype=float)
    handling = (
        np.asarray(ctrl["handling_ns"], dtype=float)
        if "handling_ns" in ctrl
        else np.full(1, np.nan)
    )
    slips = pres.get("slips") or {"count": 0, "total_ms": 0.0, "max_ms": 0.0}
    sent = np.flatnonzero(np.isfinite(tx))
    wall_ns = tx[sent[-1]] - tx[sent[0]] if sent.size > 1 else np.nan
    plant_ns = (sent[-1] - sent[0]) * period_ns if sent.size > 1 else np.nan
    return {
        "samples": n,
        "rate_hz": scenario.rate_hz,
        "missed_samples": int(np.count_nonzero(~answered)),
        "late_commands": int(counters.get("late_commands", 0)),
        "skipped_samples": int(counters.get("skipped_samples", 0)),
        "overruns": int(counters.get("overruns", 0)),
        "slips": slips,
        # plant time over wall time between the first and the last sensor frame (1: no slip)
        "realtime_factor": float(plant_ns / wall_ns) if np.isfinite(wall_ns) and wall_ns else None,
        "catch_up": pres.get("catch_up"),
        "compile_s": {"plant": pres.get("compile_s"), "controller": (cres or {}).get("compile_s")},
        "period_error_us": stats_us(np.abs(np.diff(tx) - period_ns)),
        "lateness_us": stats_us(tx - deadline),
        "latency_us": stats_us(ctrl_tx - tx),
        "round_trip_us": stats_us(rx - tx),
        "sensor_to_controller_us": stats_us(ctrl_rx - tx),
        "controller_to_plant_us": stats_us(rx - ctrl_tx),
        # the control law alone (observer, law, supply law, reference), in the running process
        "controller_compute_us": stats_us(np.where(compute > 0, compute, np.nan)),
        # frame received -> command handed to the bus, in the controller (decode, checks, step,
        # encode)
        "controller_handling_us": stats_us(np.where(handling > 0, handling, np.nan)),
        # one 1 ms sample of the plant: the compiled call (all sub-steps, the record) ...
        "plant_compute_us": stats_us(plant["plant_compute_ns"]),
        # ... and the emulator's whole interval step around it (segments, watchdog)
        "plant_handling_us": stats_us(
            plant["plant_handling_ns"] if "plant_handling_ns" in plant else np.full(1, np.nan)
        ),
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


#: Above this share of missed or slipped samples a realtime run is a statement about the host.
HOST_WARNING_FRACTION = 0.01


def host_warning(name: str, timing: dict[str, Any], mode: str) -> str:
    """One line when the host did not hold the rate (missed or slipped > 1 % of samples), so that
    nobody reads broken tracking as a control result; empty otherwise."""
    if mode != "realtime" or not timing.get("samples"):
        return ""
    n = timing["samples"]
    missed = timing["missed_samples"] / n
    slips = timing.get("slips") or {}
    slipped = (slips.get("total_ms", 0.0) * 1e-3 * timing["rate_hz"]) / n
    if max(missed, slipped) <= HOST_WARNING_FRACTION:
        return ""
    rt = timing.get("round_trip_us", {})
    p50, p99 = rt.get("p50"), rt.get("p99")
    return (
        f"hil run: WARNING {name}: this host did not hold {timing['rate_hz']:g} Hz: missed "
        f"{timing['missed_samples']} of {n} samples ({missed * 100:.2f} %), slipped "
        f"{slips.get('total_ms', 0.0):.1f} ms in {slips.get('count', 0)} stalls "
        f"({slipped * 100:.2f} %), round trip p50/p99 "
        f"{'-' if p50 is None else f'{p50:.0f}'}/{'-' if p99 is None else f'{p99:.0f}'} us: "
        "tracking figures of this run reflect the host, not the controller (see hil jitter)"
    )
