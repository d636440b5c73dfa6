"""The CANopen network's supervision faults as campaign rows: each injected, detected, and the
network brought to its safe state within its configured time.

Master and emulator run in one process on the fake clock of :mod:`hil.canopen.loopback`
(``run_in_process``), in SYNC timing with the profile's own timeouts, so that every time is
plant time, exact and independent of the host. A fault is injected just before SYNC number
``inject_at``; the row records

* ``detected``: the loop stopped with the expected reason (its status line),
* ``detect_ms``: from the injection to the end of the cycle in which the loop stopped and began
  its safe stop, against ``limit_ms``, the time the profile allows (its supervision timeout
  plus two cycles),
* ``safe_ms``: from the injection to the master's NMT stop, the end of the safe stop,
* ``valves``: the valves' final CiA 408 states (never ACTIVE; OFF: the node lost its power).

``python -m hil.canopen.campaign`` (or ``hil campaign --profile cia408``) prints the table and
writes ``campaign.json``.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from controller.controllers import ControllerConfig
from hil.canopen.cia408 import ValveState
from hil.canopen.controller import run_in_process
from hil.canopen.profile import NetworkProfile, load_network_profile
from hil.core.scenario import Scenario
from hil.wire.types import Frame
from plant_emulator.params import RigParams

SYNC_RIG = RigParams(u1_delay_samples=1, u2_delay_samples=1)
NMT_STOP = (0x000, b"\x02\x00")


@dataclass(frozen=True)
class CanopenFault:
    name: str
    what: str
    expect: str  # a substring of the loop's status that names the detection
    limit: Callable[[NetworkProfile], float]  # ms allowed from injection to the safe stop


def _cycles_ms(p: NetworkProfile, cycles: float) -> float:
    return cycles * p.sync_period_us / 1000.0


FAULTS = (
    CanopenFault(
        "valve_fault",
        "the pressure valve reports a device fault (EMCY 0xFF00, FAULT_HOLD)",
        "EMCY 0xFF00 from node 17",
        lambda p: _cycles_ms(p, 2),
    ),
    CanopenFault(
        "node_loss",
        "the pressure valve loses power (no TPDO, no heartbeat)",
        "no TPDO from ['pressure_valve'] for",
        lambda p: _cycles_ms(p, p.timeouts.missing_tpdo_cycles + 2),
    ),
    CanopenFault(
        "sensor_alarm",
        "the position sensor loses its magnet (alarm, EMCY 0x7300)",
        "sensor alarm",
        lambda p: _cycles_ms(p, 2),
    ),
    CanopenFault(
        "sensor_tpdos_lost",
        "every sensor TPDO (0x185) is lost from the injection on",
        "no sensor TPDO for",
        lambda p: _cycles_ms(p, p.timeouts.missing_tpdo_cycles + 2),
    ),
    CanopenFault(
        "rpdo_timeout",
        "the master's setpoints to the pressure valve (0x311) are lost: its RPDO deadline",
        "from node 17",
        lambda p: p.timeouts.rpdo_deadline_ms + _cycles_ms(p, 2),
    ),
    CanopenFault(
        "master_heartbeat_lost",
        "the master's heartbeat (0x701) is lost: the valves' consumer timeout",
        "EMCY",
        lambda p: p.heartbeat.device_consumer_timeout_ms + _cycles_ms(p, 2),
    ),
)
BY_NAME = {f.name: f for f in FAULTS}


def run_fault(
    fault: CanopenFault,
    profile: NetworkProfile | None = None,
    controller: str = "ofdesc",
    duration_s: float = 1.0,
    inject_at: int = 300,
) -> dict[str, Any]:
    """One row: inject ``fault`` before SYNC ``inject_at`` of a ``duration_s`` SYNC-mode run."""
    profile = profile or load_network_profile()
    state: dict[str, Any] = {"t_ns": None}
    syncs: list[int] = []

    def on_sync(rig: Any, n: int) -> None:
        if n != inject_at:
            return
        state["t_ns"] = True  # the time is that of this SYNC (read from the trace below)
        if fault.name == "valve_fault":
            rig.pv.fault("injected", 0xFF00)
        elif fault.name == "node_loss":
            rig.pv.power_off()
        elif fault.name == "sensor_alarm":
            rig.sensor.magnet_present = False

    lost_id = {"sensor_tpdos_lost": 0x185, "rpdo_timeout": 0x311, "master_heartbeat_lost": 0x701}

    def drop(f: Frame) -> bool:
        return state["t_ns"] is not None and f.arbitration_id == lost_id.get(fault.name)

    scenario = Scenario(duration_s=duration_s, rig=SYNC_RIG)
    res, rig, link, _ = run_in_process(
        profile, controller, scenario, ControllerConfig(rig=SYNC_RIG), "sync", on_sync, drop
    )
    for t, f, _who in link.trace:
        if f.arbitration_id == profile.sync_cob_id:
            syncs.append(t)
    limit_ms = float(fault.limit(profile))
    row: dict[str, Any] = {
        "fault": fault.name,
        "what": fault.what,
        "status": res.status,
        "detected": fault.expect in res.status,
        "limit_ms": limit_ms,
        "detect_ms": None,
        "safe_ms": None,
        "valves": [v.valve_state.name if v.powered else "OFF" for v in (rig.dv, rig.pv)],
        "safe_stop_problems": list(res.safe_stop_problems),
    }
    period_ms = profile.sync_period_us / 1000.0
    # the loop stopped at the end of cycle started + samples (cycles counted from 1 at start)
    stop_cycle = rig.started_at_sync + res.samples
    if res.status != "done" and len(syncs) >= inject_at:
        t0 = syncs[inject_at - 1]  # SYNC n (1-based) is syncs[n - 1]: the injection's instant
        row["detect_ms"] = max(stop_cycle - inject_at + 1, 0) * period_ms
        end = next(
            (
                t
                for t, f, who in link.trace
                if who == "master" and t >= t0 and (f.arbitration_id, f.data) == NMT_STOP
            ),
            None,
        )
        row["safe_ms"] = None if end is None else (end - t0) / 1e6
    never_active = ValveState.ACTIVE.name not in row["valves"]
    row["verdict"] = (
        "pass"
        if row["detected"]
        and row["detect_ms"] is not None
        and row["detect_ms"] <= limit_ms
        and row["safe_ms"] is not None
        and never_active
        else "fail"
    )
    return row


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    def ms(v: float | None) -> str:
        return "-" if v is None else f"{v:.1f}"

    head = f"{'fault':24s} {'detected':8s} {'detect ms':>9s} {'limit ms':>8s} {'safe ms':>8s}  {'valves (16, 17)':28s} verdict"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r['fault']:24s} {'yes' if r['detected'] else 'no':8s} {ms(r['detect_ms']):>9s} "
            f"{r['limit_ms']:8.1f} {ms(r['safe_ms']):>8s}  {', '.join(r['valves']):28s} {r['verdict']}"
        )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m hil.canopen.campaign",
        description="The CANopen network's supervision faults, each injected into a SYNC-mode "
        "run of master and emulator on a fake clock (times are plant time, exact): detected, "
        "safe stop within the profile's time. Writes DIR/campaign.json. Exit 1 if a row fails.",
    )
    p.add_argument("--profile", default="cia408", help="network profile: 'cia408' or a TOML path")
    p.add_argument("--controller", default="ofdesc", help="the loop's controller (ofdesc)")
    p.add_argument("--only", default=None, help=f"comma-separated subset of: {', '.join(BY_NAME)}")
    p.add_argument("--duration-s", type=float, default=1.0, help="each run (1.0)")
    p.add_argument("--inject-at", type=int, default=300, help="the SYNC before which (300)")
    p.add_argument("--out", default="out/canopen-campaign", help="output directory")
    args = p.parse_args(argv)
    names = list(BY_NAME) if args.only is None else [n.strip() for n in args.only.split(",")]
    unknown = [n for n in names if n not in BY_NAME]
    if unknown:
        p.error(f"unknown fault(s) {unknown}; choose from {', '.join(BY_NAME)}")
    if not 1 <= args.inject_at < args.duration_s * 1000:
        p.error("--inject-at must be a SYNC inside the run")
    profile = load_network_profile(args.profile)
    rows = []
    for i, name in enumerate(names, 1):
        print(f"[{i}/{len(names)}] {name}: {BY_NAME[name].what}", flush=True)
        rows.append(
            run_fault(BY_NAME[name], profile, args.controller, args.duration_s, args.inject_at)
        )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "campaign.json").write_text(json.dumps({"rows": rows}, indent=1) + "\n")
    print(format_table(rows))
    print(f"wrote {out / 'campaign.json'}")
    return 0 if all(r["verdict"] == "pass" for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
