"""The controller application on the CANopen network: the master plus the project's controllers.

:func:`run_loop`: boot the network (:meth:`CanopenMaster.boot`), climb the valves, then one
sample per cycle: the sensor TPDO of SYNC k is sample k (t = k T, k = 0 the first cycle with both
valves ACTIVE), the controller's step, the two RPDOs (control word 0x0F and the setpoints), the
next SYNC; supervision every cycle; a safe stop at the end or on the first fault.

SYNC mode delays every command by one sample (the valves apply it at the next SYNC), so the
controllers run with the rig compensation of that delay (``--rig sync``, the default here; see
docs/rig-compensation.md). A missing sensor TPDO is a missing sample: the last command is sent
again and the controller coasts over the gap when the next one comes (five in a row: safe stop).

``python -m hil.canopen.controller`` is the command line: on any python-can bus against the
emulator (``python -m hil.canopen.plant``) or a rig, or ``--in-process`` against the emulator in
this process without a bus (:mod:`hil.canopen.loopback`; deterministic with ``--timing
lockstep``), which also writes the emulator's results and the exact bus trace.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from controller.controllers import Controller, ControllerConfig, make_controller
from hil.canopen.master import BootError, CanopenMaster, PortLink, SdoError
from hil.canopen.profile import NetworkProfile, load_network_profile
from hil.core.clock import NS
from hil.core.errors import BusError, HilError
from hil.core.scenario import Scenario
from hil.core.signals import StopFlag
from hil.nodes.controller import Recording
from hil.wire.canbits import frame_bits
from plant_emulator.errors import InvalidInput

READY = "HIL-CANOPEN-CONTROLLER-READY"


@dataclass
class LoopResult:
    status: str  # done, stopped, fault: ..., boot failed: ...
    samples: int = 0
    missing_samples: int = 0
    overruns: int = 0
    fault: str = ""
    safe_stop_problems: list[str] = field(default_factory=list)
    boot_s: float = 0.0
    clamps: int = 0
    latency_ns: list[int] = field(default_factory=list)


def _clamp(value: float, lo: float, hi: float) -> float:
    return min(max(value, lo), hi)


def run_loop(
    master: CanopenMaster,
    controller: Controller,
    samples: int,
    stop: Callable[[], bool] = lambda: False,
    soft_margin_m: float = 0.005,
    recording: Recording | None = None,
) -> LoopResult:
    """Boot, climb, the loop for ``samples`` samples, the safe stop. Never raises for the
    network's faults: they end in the safe stop and the result says why."""
    link = master.link
    p = controller.model
    period = controller.period_s
    rec = recording or Recording(max(1, samples))
    t_boot = link.now_ns()
    try:
        master.boot()
        cyc = master.climb()
    except (BootError, SdoError) as exc:
        problems = master.safe_stop(f"boot failed: {exc}") if master.started else []
        return LoopResult(f"boot failed: {exc}", fault=str(exc), safe_stop_problems=problems)
    res = LoopResult("done", boot_s=(link.now_ns() - t_boot) / NS)
    soft_min, soft_max = p.stroke_min_m + soft_margin_m, p.stroke_max_m - soft_margin_m
    u_last = (0.0, p.u2_min_v)
    k = 0
    gap = 0
    reason = "done"
    try:
        while True:
            faults = master.supervise(cyc, running=True)
            if faults:
                reason = "fault: " + "; ".join(faults)
                res.fault = reason
                break
            if cyc.position_m is None:
                gap += 1
                res.missing_samples += 1
                master.send_command(0x0F, *u_last)  # hold the last command; the loop is alive
            else:
                y = cyc.position_m
                if gap:
                    controller.coast(y, gap)
                    gap = 0
                t0 = time.perf_counter_ns()
                try:
                    u1, u2 = controller.step(k * period, y)
                except InvalidInput as exc:
                    reason = f"fault: the control step failed: {exc}"
                    res.fault = reason
                    break
                compute = time.perf_counter_ns() - t0
                if (y >= soft_max and u1 > 0.0) or (y <= soft_min and u1 < 0.0):
                    u1 = 0.0  # never drive further out of the stroke
                    res.clamps += 1
                c1 = _clamp(u1, -p.u1_limit_v, p.u1_limit_v)
                c2 = _clamp(u2, p.u2_min_v, p.u2_max_v)
                if c1 != u1 or c2 != u2 or not (math.isfinite(u1) and math.isfinite(u2)):
                    res.clamps += 1
                u1, u2 = (c1, c2) if math.isfinite(c1) and math.isfinite(c2) else (0.0, p.u2_min_v)
                master.send_command(0x0F, u1, u2)
                t_tx = link.now_ns()
                u_last = (u1, u2)
                if master.timing == "sync" and t_tx > cyc.sync_ns + master.period_ns:
                    res.overruns += 1
                row = rec.row()
                row[0] = k
                row[1] = cyc.sensor_rx_ns
                row[2] = compute
                row[3] = y
                row[4] = controller.reference(k * period)[0]
                row[5] = u1
                row[6] = u2
                row[7:12] = (
                    controller.arrays[3][0:5] if controller.observer is not None else math.nan
                )
                row[12] = t_tx
                row[13] = t_tx - cyc.sensor_rx_ns
                res.latency_ns.append(t_tx - cyc.sync_ns)
            k += 1
            if k >= samples or stop():
                reason = "done" if k >= samples else "stopped"
                break
            cyc = master.cycle()
    except BusError as exc:
        reason = f"fault: bus: {exc}"
        res.fault = reason
    res.samples = k
    res.status = reason
    try:
        res.safe_stop_problems = master.safe_stop(reason)
    except BusError as exc:
        res.safe_stop_problems = [f"bus: {exc}"]
    return res


def run_in_process(
    profile: NetworkProfile,
    controller_name: str,
    scenario: Scenario,
    config: ControllerConfig,
    timing: str = "lockstep",
    on_sync: Callable[[Any, int], None] | None = None,
    drop: Callable[[Any], bool] | None = None,
    before_boot: Callable[[Any], None] | None = None,
) -> tuple[LoopResult, Any, Any, Recording]:
    """Master and emulator in one process (:mod:`hil.canopen.loopback`): (loop result, the rig,
    the link with its trace, the controller's recording). ``on_sync(rig, n)`` before the n-th
    SYNC, ``drop(frame)`` and ``before_boot(rig)`` inject faults."""
    from hil.canopen.loopback import LoopbackLink
    from hil.canopen.plant import CanopenRig

    rig = CanopenRig(profile, scenario, config, timing)
    link = LoopbackLink(
        rig,
        start_ns=0,
        sync_advance_ns=profile.sync_period_us * 1000 if timing == "lockstep" else 0,
        on_sync=None if on_sync is None else (lambda n: on_sync(rig, n)),
        drop=drop,
    )
    link.power_on()
    if before_boot is not None:
        before_boot(rig)
    master = CanopenMaster(profile, link, timing)
    ctrl = make_controller(controller_name, config, scenario.trajectory, scenario.period_s)
    rec = Recording(scenario.samples)
    result = run_loop(master, ctrl, scenario.samples, recording=rec)
    return result, rig, link, rec


def bus_load(frames: Sequence[tuple[int, bytes]], seconds: float, bitrate: int) -> dict[str, float]:
    """Exact stuffed bits of the frames against the bit rate over ``seconds``."""
    bits = sum(frame_bits(i, d) for i, d in frames)
    return {
        "frames": len(frames),
        "bits": bits,
        "seconds": seconds,
        "load_pct": 100.0 * bits / seconds / bitrate,
    }


# --------------------------------------------------------------------------- command line


def add_options(p: argparse.ArgumentParser) -> None:
    from hil.apps.scenario_options import add_scenario_options
    from hil.bus.config import add_bus_options

    p.add_argument("--profile", default="cia408", help="network profile: 'cia408' or a TOML path")
    p.add_argument(
        "--controller", default="ofdesc", help="pid, smc, ofc, ofdc or ofdesc (default ofdesc)"
    )
    p.add_argument(
        "--timing",
        choices=("sync", "event", "lockstep"),
        default=None,
        help="sync: SYNC on the wall clock (the master is the time master; default: the profile's); "
        "lockstep: each SYNC as soon as the last sample is answered (deterministic); event: the "
        "sensor's cyclic timer wakes the loop",
    )
    p.add_argument(
        "--in-process",
        action="store_true",
        help="run the emulator in this process without a bus (deterministic; writes its "
        "results and the exact bus trace too)",
    )
    p.add_argument(
        "--out", default="out/canopen-controller", help="directory for controller.json/.npz"
    )
    p.add_argument(
        "--log", default=None, help="bus log (.log candump, .blf, .asc; default OUT/bus.log)"
    )
    p.add_argument("--no-log", action="store_true", help="do not record the bus")
    add_scenario_options(p, many_controllers=False, default_rig="sync")
    add_bus_options(p)


def _summary(res: LoopResult, master: CanopenMaster) -> dict[str, Any]:
    lat = np.array(res.latency_ns, dtype=np.int64)
    return {
        "status": res.status,
        "samples": res.samples,
        "missing_samples": res.missing_samples,
        "overruns": res.overruns,
        "fault": res.fault,
        "safe_stop_problems": res.safe_stop_problems,
        "boot_s": res.boot_s,
        "command_clamps": res.clamps,
        "latency_us": {
            q: float(np.percentile(lat, v)) / 1e3
            for q, v in (("p50", 50), ("p99", 99), ("max", 100))
        }
        if lat.size
        else {},
        "master": master.report(),
    }


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m hil.canopen.controller",
        description="The controller as CANopen master of a CiA 406 sensor and two CiA 408 valves "
        "(hil controller --profile cia408): boot, configure, SYNC, the loop with the project's "
        "controllers, supervision, safe stop.",
    )
    add_options(p)
    args = p.parse_args(argv)
    stop = StopFlag()
    from hil.apps.scenario_options import scenario_from_args

    try:
        profile = load_network_profile(args.profile)
        scenario, config = scenario_from_args(args)
        timing = args.timing or profile.timing
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
    except (HilError, OSError) as exc:
        print(f"hil.canopen.controller: error: {exc}", file=sys.stderr)
        return 2
    if args.in_process:
        return _main_in_process(profile, args.controller, scenario, config, timing, out)
    from hil.bus.config import bus_config_from_args, open_bus
    from hil.bus.port import BusPort

    try:
        cfg = bus_config_from_args(args)
        log_path = None if args.no_log else (Path(args.log) if args.log else out / "bus.log")
        port = BusPort(
            open_bus(cfg),
            record=not args.no_log,
            channel_name=cfg.channel or "can0",
            log_path=log_path,
        )
        ctrl = make_controller(args.controller, config, scenario.trajectory, scenario.period_s)
        master = CanopenMaster(
            profile, PortLink(port), timing, log=lambda m: print(f"  master: {m}", file=sys.stderr)
        )
    except (HilError, OSError) as exc:
        print(f"hil.canopen.controller: error: {exc}", file=sys.stderr)
        return 2
    from hil.nodes.controller import warm_up

    warm = warm_up(master.codec, ctrl)
    print(
        f"hil.canopen.controller: {cfg.describe()}, {timing}, {args.controller}, kernels in {warm:.2f} s",
        file=sys.stderr,
    )
    print(READY, flush=True)
    rec = Recording(scenario.samples)
    t0 = time.monotonic_ns()
    res = run_loop(master, ctrl, scenario.samples, stop=stop, recording=rec)
    wall = (time.monotonic_ns() - t0) / NS
    doc = {
        **_summary(res, master),
        "controller": args.controller,
        "timing": timing,
        "wall_s": wall,
        "bus": port.stats(),
        "bus_config": cfg.describe(),
        "profile": str(profile.path),
    }
    port.close()
    (out / "controller.json").write_text(json.dumps(doc, indent=1, default=str))
    np.savez_compressed(out / "controller.npz", allow_pickle=False, **rec.arrays())
    print(
        f"hil.canopen.controller: {res.status}; {res.samples} samples; results in {out}",
        file=sys.stderr,
    )
    return 0 if res.status in ("done", "stopped") else 1


def _main_in_process(
    profile: NetworkProfile,
    name: str,
    scenario: Scenario,
    config: ControllerConfig,
    timing: str,
    out: Path,
) -> int:
    from hil.analysis.report import controller_metrics
    from hil.orchestration.results import result_from_records

    t0 = time.perf_counter()
    res, rig, link, rec = run_in_process(profile, name, scenario, config, timing)
    wall = time.perf_counter() - t0
    (out / "bus.log").write_text("\n".join(link.candump()) + "\n")
    plant = rig.plant.arrays()
    pres = rig.result()
    frames = [(f.arbitration_id, f.data) for _, f, _ in link.trace]
    seconds = (link.t_ns - link.start_ns) / NS
    doc: dict[str, Any] = {
        "status": res.status,
        "samples": res.samples,
        "fault": res.fault,
        "boot_s": res.boot_s,
        "timing": timing,
        "wall_s": wall,
        "bus_load": bus_load(frames, seconds, profile.bitrate) if seconds > 0 else {},
    }
    if res.samples and len(plant["t_s"]):
        n = min(res.samples, len(plant["t_s"]))
        result = result_from_records(
            name,
            scenario,
            {k: v[:n] for k, v in plant.items()},
            {k: v for k, v in rec.arrays().items()},
            pres,
        )
        doc["metrics"] = controller_metrics(result)
    (out / "controller.json").write_text(json.dumps(doc, indent=1, default=str))
    (out / "plant.json").write_text(json.dumps(pres, indent=1, default=str))
    np.savez_compressed(out / "plant.npz", allow_pickle=False, **plant)
    np.savez_compressed(out / "controller.npz", allow_pickle=False, **rec.arrays())
    m = doc.get("metrics", {})
    print(
        f"hil.canopen.controller (in process, {timing}): {res.status}; {res.samples} samples; "
        f"max |e| {m.get('max_abs_error_mm', float('nan')):.4f} mm; bus load "
        f"{doc['bus_load'].get('load_pct', float('nan')):.1f} %; results in {out}",
        file=sys.stderr,
    )
    return 0 if res.status in ("done", "stopped") else 1


if __name__ == "__main__":
    raise SystemExit(main())
