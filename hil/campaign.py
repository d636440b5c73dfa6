"""``hil campaign``: a matrix of fault scenarios, each run in real time with the emulator and the
controller processes, each judged on detection, safe state, actuation and physical limits.

Per scenario (``campaign.json``, a list): ``fault``, ``injected``, ``detected``,
``detection_time_ms``, ``safe_state_reached``, ``safe_state_time_ms``,
``actuated_invalid_frames``, ``max_abs_error_mm``, ``max_pressure_bar``, ``end_stop_contact``,
``verdict``; plus the evidence (counters, events) the verdict rests on.

Times are measured from the data, not from the wall clock of the injection: the safe-state time
is the time from the last valid input the node had to the moment it entered its safe state, which
is exactly what its timeout promises to bound.
"""

from __future__ import annotations

import argparse
import copy
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from hil.codec import Codec, load_profile
from hil.controller_node import ControllerSafety
from hil.plant_node import ValveSafety
from hil.run import load_run, run_one
from hil.scenario_args import log, prepare_out, scenario_from_args

ONSET_S = 2.0


@dataclass(frozen=True)
class FaultScenario:
    name: str
    faults: str = ""
    detect: tuple[str, ...] = ()  # first_seen keys (plant: or controller:) that count as detection
    timeout: str | None = None  # "valve" or "controller": a fault that must end in a safe state
    kill_controller_at: float | None = None
    restart_controller_at: float | None = None
    kill_plant_at: float | None = None
    description: str = ""


def _window(t1: float = ONSET_S, t2: float = ONSET_S + 1.5) -> str:
    return f"t1={t1},t2={t2}"


SCENARIOS = (
    FaultScenario("baseline", description="no fault: what the machine does on its own"),
    FaultScenario(
        "loss_1pct",
        f"drop:id=0x110,p=0.01,{_window()};drop:id=0x100,p=0.01,{_window()}",
        (
            "plant:e2e_ok_some_lost",
            "plant:e2e_wrong_sequence",
            "controller:e2e_ok_some_lost",
            "controller:e2e_wrong_sequence",
        ),
        description="1 % of command and position frames lost",
    ),
    FaultScenario(
        "loss_10pct",
        f"drop:id=0x110,p=0.1,{_window()};drop:id=0x100,p=0.1,{_window()}",
        (
            "plant:e2e_ok_some_lost",
            "plant:e2e_wrong_sequence",
            "controller:e2e_ok_some_lost",
            "controller:e2e_wrong_sequence",
        ),
        description="10 % of command and position frames lost",
    ),
    FaultScenario(
        "loss_burst",
        f"drop:id=0x110,burst=30,t1={ONSET_S}",
        ("plant:e2e_wrong_sequence", "plant:watchdog_trip"),
        timeout="valve",
        description="30 consecutive command frames lost",
    ),
    FaultScenario(
        "crc_corrupt",
        f"corrupt:id=0x110,p=0.05,{_window()}",
        ("plant:rejected_wrong_crc",),
        description="5 % of command frames with one bit flipped",
    ),
    FaultScenario(
        "repeated_counter",
        f"duplicate:id=0x110,p=0.1,{_window()}",
        ("plant:rejected_duplicate", "plant:e2e_repeated"),
        description="10 % of command frames sent twice (same counter)",
    ),
    FaultScenario(
        "out_of_order",
        f"reorder:id=0x110,p=0.05,{_window()}",
        ("plant:rejected_out_of_order", "plant:e2e_wrong_sequence"),
        description="5 % of command frames overtaken by their successor",
    ),
    FaultScenario(
        "delay_5ms",
        f"delay:id=0x110,ms=5,{_window(ONSET_S, ONSET_S + 0.3)}",
        ("plant:rejected_stale_command", "plant:watchdog_trip"),
        timeout="valve",
        description="commands 5 ms late for 0.3 s",
    ),
    FaultScenario(
        "delay_50ms",
        f"delay:id=0x110,ms=50,{_window(ONSET_S, ONSET_S + 0.3)}",
        ("plant:rejected_stale_command", "plant:watchdog_trip"),
        timeout="valve",
        description="commands 50 ms late for 0.3 s",
    ),
    FaultScenario(
        "sensor_freeze",
        f"sensor_freeze:{_window(ONSET_S, ONSET_S + 0.3)}",
        ("controller:sensor_freeze",),
        timeout="controller-freeze",
        description="the sensor repeats one position for 0.3 s",
    ),
    FaultScenario(
        "sensor_spike",
        f"sensor_spike:m=0.01,t1={ONSET_S}",
        ("controller:rejected_implausible_position",),
        description="one position 10 mm off",
    ),
    FaultScenario(
        "controller_kill",
        kill_controller_at=ONSET_S,
        detect=("plant:watchdog_trip",),
        timeout="valve",
        description="SIGKILL of the controller process",
    ),
    FaultScenario(
        "controller_restart",
        kill_controller_at=ONSET_S,
        restart_controller_at=ONSET_S + 0.5,
        detect=("plant:watchdog_trip",),
        timeout="valve",
        description="controller killed, a new one started 0.5 s later must re-arm",
    ),
    FaultScenario(
        "emulator_kill",
        kill_plant_at=ONSET_S,
        detect=("controller:position_timeout",),
        timeout="controller",
        description="SIGKILL of the emulator process",
    ),
)


def _first_after(
    seen: dict[str, float], keys: tuple[str, ...], side: str, t0: float
) -> float | None:
    times = [
        seen[k.split(":", 1)[1]]
        for k in keys
        if k.startswith(side + ":")
        and k.split(":", 1)[1] in seen
        and seen[k.split(":", 1)[1]] >= t0 - 0.05
    ]
    return min(times) if times else None


def evaluate(sc: FaultScenario, directory: Path, scenario: Any, period_s: float) -> dict[str, Any]:
    """Judge one scenario from what the processes wrote."""
    pres = _json(directory / "plant.json")
    cres = _json(directory / "controller.json")
    fault_reports = [_json(directory / f) for f in ("faults_plant.json", "faults_controller.json")]
    injected = sum(sum(r.get("injected", {}).values()) for r in fault_reports if r)
    injected += sum((pres or {}).get("plant_faults", {}).get("injected", {}).values())
    injected += sum(1 for t in (sc.kill_controller_at, sc.kill_plant_at) if t is not None)
    # the fault's onset: its first injection if one was recorded (a random loss starts with the
    # first frame actually lost), else the scheduled time (process kills)
    firsts = [t for r in fault_reports if r for t in r.get("first_injection_s", {}).values()]
    firsts += list((pres or {}).get("plant_faults", {}).get("first_t_s", {}).values())
    onset = min(firsts) if firsts else ONSET_S
    plant_seen = (pres or {}).get("first_seen", {})
    ctrl_seen = dict((cres or {}).get("first_seen", {}))
    if cres:
        for _, t, what in cres.get("events", []):
            if what.startswith("FAULT: no valid position"):
                ctrl_seen.setdefault("position_timeout", t)
    plant_events = (pres or {}).get("events", [])
    trips = [t for t, what in plant_events if what.startswith("watchdog") and t >= onset - 0.05]
    plant_seen = {k: v for k, v in plant_seen.items() if k != "watchdog_trip"}
    if trips:  # the first trip after the onset (earlier ones belong to the machine, not the fault)
        plant_seen["watchdog_trip"] = trips[0]
    times = [
        t
        for t in (
            _first_after(plant_seen, sc.detect, "plant", onset),
            _first_after(ctrl_seen, sc.detect, "controller", onset),
        )
        if t is not None
    ]
    detected = bool(times) if sc.detect else None
    detection_ms = (min(times) - onset) * 1e3 if times else None
    safe, safe_ms, limit_ms = _safe_state(sc, directory, pres, cres, onset, period_s)
    result: dict[str, Any] = {
        "fault": sc.name,
        "description": sc.description,
        "spec": sc.faults,
        "injected": injected,
        "detected": detected,
        "detection_time_ms": detection_ms,
        "safe_state_reached": safe,
        "safe_state_time_ms": safe_ms,
        "safe_state_limit_ms": limit_ms,
        "actuated_invalid_frames": _actuated_invalid(pres, fault_reports),
        "max_abs_error_mm": None,
        "max_pressure_bar": None,
        "end_stop_contact": None,
        "watchdog_trips": (pres or {}).get("counters", {}).get("watchdog_trips", 0),
        "controller_faults": (cres or {}).get("counters", {}).get("faults", 0),
        "missed_samples": (pres or {}).get("missed_samples"),
        "plant_counters": (pres or {}).get("counters", {}),
        "controller_counters": (cres or {}).get("counters", {}),
    }
    if pres is not None and (directory / "plant.npz").exists():
        p = dict(np.load(directory / "plant.npz"))
        y = p["y_m"]
        lo, hi = scenario.plant.stroke_min_m, scenario.plant.stroke_max_m
        result["end_stop_contact"] = bool(np.any((y <= lo) | (y >= hi)))
        result["max_pressure_bar"] = float(max(np.max(p["p1_pa"]), np.max(p["p2_pa"]))) / 1e5
        try:
            res, *_ = load_run(directory, "x", scenario)
            err = res.series["error_m"][res.window_mask()]
            result["max_abs_error_mm"] = float(np.nanmax(np.abs(err))) * 1e3
        except Exception:
            result["max_abs_error_mm"] = None
    ok = (
        (detected is not False)
        and result["actuated_invalid_frames"] == 0
        and not result["end_stop_contact"]
    )
    if sc.timeout is not None:
        ok = (
            ok
            and bool(safe)
            and safe_ms is not None
            and limit_ms is not None
            and safe_ms <= limit_ms
        )
    if sc.restart_controller_at is not None:
        rearmed = any(
            "re-armed" in what for t, what in plant_events if t > sc.restart_controller_at
        )
        result["rearmed_after_restart"] = rearmed
        ok = ok and rearmed
    result["verdict"] = "pass" if ok else "fail"
    return result


def _safe_state(
    sc: FaultScenario,
    directory: Path,
    pres: dict[str, Any] | None,
    cres: dict[str, Any] | None,
    onset: float,
    period_s: float,
) -> tuple[bool | None, float | None, float | None]:
    if sc.timeout is None:
        return None, None, None
    if sc.timeout == "valve" and pres is not None:
        limit = ValveSafety().watchdog_samples * period_s * 1e3 + period_s * 1e3
        actuated = sorted(k for k, _, _ in pres.get("actuated", []))
        for t, what in pres.get("events", []):
            if what.startswith("watchdog") and t >= onset - 0.05:
                k_fault = round(t / period_s)
                last = max((k for k in actuated if k < k_fault), default=None)
                if last is None:
                    return True, None, limit
                return True, (k_fault - last) * period_s * 1e3, limit
        return False, None, limit
    if sc.timeout in ("controller", "controller-freeze") and cres is not None:
        if sc.timeout == "controller":
            limit = ControllerSafety().position_timeout_s * 1e3 + period_s * 1e3
        else:
            limit = (ControllerSafety().freeze_samples + 1) * period_s * 1e3 + period_s * 1e3
        ctrl = (
            dict(np.load(directory / "controller.npz"))
            if (directory / "controller.npz").exists()
            else {}
        )
        for t_ns, t, what in cres.get("events", []):
            if not what.startswith("FAULT") or t < onset - 0.05:
                continue
            if sc.timeout == "controller" and ctrl:
                rx = ctrl["rx_ns"][ctrl["rx_ns"] < t_ns]
                return True, (t_ns - int(rx.max())) / 1e6 if rx.size else None, limit
            return True, (t - onset) * 1e3, limit
        return False, None, limit
    return False, None, None


def _actuated_invalid(pres: dict[str, Any] | None, reports: list[dict[str, Any] | None]) -> int:
    """Frames the valves acted on that were corrupted, out of order, or older than allowed."""
    if pres is None:
        return 0
    actuated = [(k, i, bytes.fromhex(d)) for k, i, d in pres.get("actuated", [])]
    bad = {
        (i, d)
        for r in reports
        if r
        for kind, i, d in r.get("bad_frames", [])
        if kind in ("corrupt", "reordered")
    }
    count = sum(1 for _, i, d in actuated if (i, d.hex()) in bad)
    codec = Codec(load_profile(pres.get("profile", "default")))
    max_age = pres.get("safety", {}).get("max_command_age", ValveSafety().max_command_age)
    for k, i, d in actuated:
        try:
            part = codec.decode(i, d)
        except Exception:
            count += 1
            continue
        if part.sample is not None and (k - part.sample) % 65536 > max_age:
            count += 1
    return count


def _json(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def format_table(rows: list[dict[str, Any]]) -> str:
    head = (
        f"{'fault':<20}{'injected':>9}{'detected':>9}{'detect ms':>10}{'safe':>6}{'safe ms':>9}"
        f"{'limit':>7}{'bad act':>8}{'max|e| mm':>10}{'p max bar':>10}{'stop':>6}{'verdict':>8}"
    )
    lines = [head, "-" * len(head)]

    def f(v: Any, fmt: str = ".1f") -> str:
        if v is None:
            return "-"
        if isinstance(v, bool):
            return "yes" if v else "no"
        return format(v, fmt) if isinstance(v, float) else str(v)

    for r in rows:
        lines.append(
            f"{r['fault']:<20}{f(r['injected']):>9}{f(r['detected']):>9}{f(r['detection_time_ms']):>10}"
            f"{f(r['safe_state_reached']):>6}{f(r['safe_state_time_ms']):>9}{f(r['safe_state_limit_ms'], '.0f'):>7}"
            f"{f(r['actuated_invalid_frames']):>8}{f(r['max_abs_error_mm'], '.3f'):>10}"
            f"{f(r['max_pressure_bar']):>10}{f(r['end_stop_contact']):>6}{r['verdict']:>8}"
        )
    return "\n".join(lines)


def add_campaign_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--controller", default="ofdesc", help="algorithm in the loop (default ofdesc)")
    p.add_argument(
        "--only",
        default=None,
        help=f"comma-separated subset of: {', '.join(s.name for s in SCENARIOS)}",
    )


def cmd_campaign(args: argparse.Namespace) -> int:
    from hil.bus import free_udp_port
    from hil.run import bus_config_from_args

    args.mode = "realtime"
    args.log_format = "log"
    scenario, _ = scenario_from_args(args)
    out = prepare_out(args.out)
    chosen = list(SCENARIOS)
    if args.only:
        names = {n.strip() for n in args.only.split(",")}
        unknown = names - {s.name for s in SCENARIOS}
        if unknown:
            from plant_emulator.errors import ParameterError

            raise ParameterError(f"unknown scenario(s) {sorted(unknown)}")
        chosen = [s for s in SCENARIOS if s.name in names]
    bus_cfg = bus_config_from_args(args, udp_port=free_udp_port())
    rows = []
    for i, sc in enumerate(chosen):
        log(f"[{i + 1}/{len(chosen)}] {sc.name}: {sc.description}")
        a = copy.copy(args)
        a.faults = sc.faults or None
        a.kill_controller_at = sc.kill_controller_at
        a.restart_controller_at = sc.restart_controller_at
        a.kill_plant_at = sc.kill_plant_at
        sub = run_one(args.controller, a, bus_cfg, scenario, out / sc.name)
        row = evaluate(sc, sub, scenario, scenario.period_s)
        rows.append(row)
        log(
            f"    -> {row['verdict']}: detected {row['detected']}, safe {row['safe_state_reached']} "
            f"in {row['safe_state_time_ms']} ms, invalid actuations {row['actuated_invalid_frames']}"
        )
    (out / "campaign.json").write_text(json.dumps(rows, indent=2, default=str) + "\n")
    table = format_table(rows)
    (out / "campaign.txt").write_text(table + "\n")
    print(table)
    log(f"wrote {out / 'campaign.json'}")
    return 0 if all(r["verdict"] == "pass" for r in rows if r["fault"] != "baseline") else 1
