"""The two bus processes (``hil plant``, ``hil controller``) and ``hil run``, which starts both.

``hil run`` resolves one bus configuration, starts the controller, waits until it listens,
starts the emulator, waits for the scenario to end, stops both (also on Ctrl-C or failure: no
process is left behind), reads what each wrote and reports like ``hil sim``, plus the bus.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from controller.controllers import CONTROLLER_NAMES, ControllerConfig, make_controller
from hil.bus import (
    BusConfig,
    add_bus_options,
    id_filters,
    open_bus,
    parse_bus_kwargs,
    resolve_bus_config,
)
from hil.codec import Codec, load_profile
from hil.controller_node import (
    ControllerNode,
    ControllerRunSettings,
    ControllerSafety,
    run_controller,
)
from hil.errors import HilError
from hil.fault_spec import FaultRule, parse_faults, rules_to_spec, senders_for
from hil.io import BusPort
from hil.plant_faults import PlantFaults
from hil.plant_node import MODES, PlantEmulator, PlantRunSettings, run_plant
from hil.rt import (
    add_rt_options,
    add_wait_options,
    apply_realtime,
    machine_info,
    options_from_args,
    release_realtime,
)
from hil.scenario_args import (
    add_rig_options,
    log,
    rig_args,
    rig_from_args,
    rig_settings,
    scenario_from_args,
    with_valves,
)
from hil.sim import CONTROLLER_SERIES, PLANT_SERIES, Scenario, SimResult, merge_series
from hil.warmup import warm_up
from plant_emulator.jit import cache_dir as jit_cache_dir

READY = "HIL-CONTROLLER-READY"
PLANT_T0 = "HIL-PLANT-T0"  # followed by the monotonic time of sample 0, in ns


# --------------------------------------------------------------------------- shared helpers


def bus_config_from_args(args: argparse.Namespace, udp_port: int | None = None) -> BusConfig:
    return resolve_bus_config(
        interface=args.interface,
        channel=args.channel,
        bitrate=args.bitrate,
        config_file=args.can_config,
        kwargs=parse_bus_kwargs(args.bus_kwarg),
        udp_port=udp_port,
    )


def add_fault_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--faults",
        default=None,
        metavar="SPEC",
        help="inject faults: rules 'kind:key=value,...' separated by ';' or @file "
        "(see hil.fault_spec: drop, delay, duplicate, reorder, corrupt, "
        "sensor_freeze, sensor_noise, sensor_spike, sensor_dropout, "
        "sensor_quantise, spool_stuck, prv_slow)",
    )
    p.add_argument(
        "--fault-seed", type=int, default=1, help="seed of the fault generator (default 1)"
    )


def with_faults(
    cfg: BusConfig, rules: list[FaultRule], seed: int, report: Path | None
) -> BusConfig:
    """The same bus behind the fault injection interface, if any bus rule applies."""
    bus_rules = [r for r in rules if r.is_bus]
    if not bus_rules:
        return cfg
    kwargs: dict[str, Any] = {
        **cfg.kwargs,
        "inner_interface": cfg.interface,
        "faults": rules_to_spec(bus_rules),
        "seed": seed,
    }
    if report is not None:
        kwargs["report"] = str(report)
    return BusConfig(
        "hil_faults",
        cfg.channel,
        cfg.bitrate,
        kwargs,
        f"{cfg.reason}; faults injected ({len(bus_rules)} rules)",
    )


def _write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    tmp = path.with_suffix(".tmp.npz")
    np.savez_compressed(tmp, **arrays)  # type: ignore[arg-type]
    tmp.replace(path)


def _write_json(path: Path, doc: dict[str, Any]) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(doc, indent=2, default=str) + "\n")
    tmp.replace(path)


class Interrupted(HilError):
    """``hil run`` was told to stop (SIGINT or SIGTERM): children are stopped, nothing is left."""


def _raise_interrupted(signum: int, _frame: object) -> None:
    raise Interrupted(f"stopped by {signal.Signals(signum).name}")


def _spawn(
    cmd: list[str], children: list[subprocess.Popen[str]], **kwargs: Any
) -> subprocess.Popen[str]:
    """Start a child with SIGINT/SIGTERM held back until it is in ``children``, so that an
    interrupt can never arrive between fork and bookkeeping and leave a child behind."""
    blocked = {signal.SIGINT, signal.SIGTERM}
    old = signal.pthread_sigmask(signal.SIG_BLOCK, blocked)
    try:  # the child must not inherit the blocked mask
        proc = subprocess.Popen(
            cmd,
            text=True,
            preexec_fn=lambda: signal.pthread_sigmask(signal.SIG_SETMASK, old),
            **kwargs,
        )
        children.append(proc)
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)
    return proc


class _StopFlag:
    """SIGTERM/SIGINT set a flag; the loops look at it between frames."""

    def __init__(self) -> None:
        self.stop = False
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, self._set)
            signal.signal(signal.SIGINT, self._set)

    def _set(self, *_: object) -> None:
        self.stop = True


# --------------------------------------------------------------------------- hil plant


def add_plant_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--profile",
        default="default",
        help="device profile: 'default', 'canopen' or a TOML path (default: default)",
    )
    p.add_argument(
        "--mode",
        choices=MODES,
        default="realtime",
        help="realtime: wall clock, like a rig; lockstep: sample k+1 only after the "
        "command answering k arrived (deterministic)",
    )
    p.add_argument(
        "--telemetry-every",
        type=int,
        default=10,
        help="publish telemetry every N samples (default 10; 0: never)",
    )
    p.add_argument(
        "--start-delay-s",
        type=float,
        default=0.2,
        help="realtime: first sample this long after start (default 0.2)",
    )
    p.add_argument(
        "--lockstep-timeout-s",
        type=float,
        default=0.02,
        help="lockstep: resend the sample (same counter and value, fresh alive counter) after "
        "max(this, 5 x the smoothed round trip) without an answer (default 0.02)",
    )
    p.add_argument(
        "--lockstep-give-up-s",
        type=float,
        default=30.0,
        help="lockstep: give up (error) after this long without an answer (default 30)",
    )
    p.add_argument(
        "--out", default="out/plant", help="directory for plant.json/.npz (default out/plant)"
    )
    p.add_argument(
        "--log",
        default=None,
        help="bus log file; the extension picks the format: .log (candump), .blf, .asc "
        "(default OUT/bus.log)",
    )
    p.add_argument("--no-log", action="store_true", help="do not record the bus")
    add_fault_options(p)
    add_catch_up_option(p)
    p.add_argument(
        "--slip-threshold-s",
        type=float,
        default=0.0,
        help="slip policy: the emulator's own lateness that counts as a stall "
        "(default 0: a quarter period)",
    )
    add_wire_time_option(p)
    add_wait_options(add_rt_options(p))
    add_bus_options(p)


def add_catch_up_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--catch-up",
        choices=("slip", "skip", "burst"),
        default="slip",
        help="realtime, when the emulator itself falls behind (it was descheduled): 'slip' its "
        "wall-clock grid by that lateness, so plant time pauses and nothing is integrated with a "
        "stale command (default; every slip is counted and reported); or keep the strict wall "
        "clock and 'skip' the samples missed (a sensor's fixed grid) or send them in a 'burst'",
    )


def add_wire_time_option(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--wire-time",
        action="store_true",
        help="delay every received frame by its transmission time at the bus bitrate "
        "(exact stuffed bits) and the wait behind a frame in flight",
    )


def cmd_plant(args: argparse.Namespace) -> int:
    flag = _StopFlag()  # first: a SIGTERM during start-up still ends in written results
    scenario, config = scenario_from_args(args)
    codec = Codec(load_profile(args.profile))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rules = [r for r in parse_faults(args.faults, senders_for(codec)) if r.node == "plant"]
    bus_cfg = with_faults(
        bus_config_from_args(args), rules, args.fault_seed, out / "faults_plant.json"
    )
    log(
        f"hil plant: {bus_cfg.describe()}, profile {args.profile}, {args.mode}, "
        f"{scenario.rate_hz:g} Hz, {scenario.duration_s:g} s"
    )
    log_path = None if args.no_log else (Path(args.log) if args.log else out / "bus.log")
    port = BusPort(
        open_bus(bus_cfg),
        record=not args.no_log,
        channel_name=bus_cfg.channel or "can0",
        wire_bitrate=bus_cfg.bitrate if args.wire_time else None,
        log_path=log_path,
    )
    plant_rules = [r for r in rules if not r.is_bus]
    emu = PlantEmulator(
        scenario,
        codec,
        telemetry_every=args.telemetry_every,
        config=config,
        faults=PlantFaults(plant_rules, args.fault_seed) if plant_rules else None,
    )
    for r in rules:
        log(f"hil plant: fault injected: {r.describe()}")
    settings = PlantRunSettings(
        mode=args.mode,
        lockstep_timeout_s=args.lockstep_timeout_s,
        lockstep_give_up_s=args.lockstep_give_up_s,
        start_delay_s=args.start_delay_s,
        catch_up=args.catch_up,
        slip_threshold_s=args.slip_threshold_s,
        wait=args.wait,
        spin_s=args.spin_us * 1e-6,
    )
    warm = warm_up(codec)
    log(f"hil plant: compiled kernels ready in {warm:.2f} s (numba cache {jit_cache_dir()})")
    rt_opts = options_from_args(args)
    rt = apply_realtime(rt_opts)
    log(f"hil plant: real-time settings: {rt.describe()}")
    every = max(1, round(scenario.rate_hz))
    status = "done"

    def progress(k: int) -> None:
        if (k + 1) % every == 0:
            log(
                f"  plant: {(k + 1) / scenario.rate_hz:6.1f} / {scenario.duration_s:g} s, "
                f"missed {emu.counters.get('missed_samples')}, rejected {emu.rejected()}"
            )

    try:
        run_plant(
            emu,
            port.send,
            port.recv_stamped,
            settings,
            on_sample=progress,
            on_start=lambda t0: print(f"{PLANT_T0} {t0}", flush=True),
            stop=lambda: flag.stop,
            after_sample=port.flush,
        )
        if flag.stop and not emu.finished:
            status = "stopped"
    except HilError as exc:
        status = f"error: {exc}"
        log(f"hil plant: {exc}")
    except KeyboardInterrupt:
        status = "interrupted"
    finally:
        release_realtime(rt_opts)
        result = emu.result()
        result.update(
            {
                "status": status,
                "bus": port.stats(),
                "bus_config": dataclasses.asdict(bus_cfg),
                "profile": args.profile,
                "mode": args.mode,
                "realtime": rt.as_dict(),
                "wire_time": bool(args.wire_time),
                "machine": machine_info(),
                "plant_faults": emu.fault_report(),
                "actuated": [(k, i, d.hex()) for k, i, d in emu.actuated],
                "first_seen": emu.first_seen,
                "slips": emu.slips.as_dict() if emu.slips is not None else None,
                "catch_up": args.catch_up,
                "compile_s": warm,
            }
        )
        if log_path is not None:
            result["log"] = str(log_path)
            result["log_frames"] = port.close_log()
        _write_npz(out / "plant.npz", emu.arrays())
        _write_json(out / "plant.json", result)
        port.close()
    return 0 if status in ("done", "stopped") else 1


# --------------------------------------------------------------------------- hil controller


def add_controller_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--controller",
        default="ofdesc",
        choices=CONTROLLER_NAMES,
        help="algorithm (default ofdesc)",
    )
    p.add_argument(
        "--profile",
        default="default",
        help="device profile: 'default', 'canopen' or a TOML path (default: default)",
    )
    p.add_argument(
        "--rate-hz",
        type=float,
        default=1000.0,
        help="sample rate of the position frames, Hz (default 1000)",
    )
    p.add_argument(
        "--duration-s",
        type=float,
        default=None,
        help="stop after answering this much (default: run until idle or stopped)",
    )
    p.add_argument("--trajectory", default="sine", help="reference trajectory (see hil sim --help)")
    p.add_argument(
        "--discretisation",
        choices=("exact", "euler"),
        default="exact",
        help="observer discretisation (default exact)",
    )
    p.add_argument(
        "--no-load-estimate",
        action="store_true",
        help="OFDESC: leave d1_hat out of the supply pressure law",
    )
    p.add_argument(
        "--status-every",
        type=int,
        default=10,
        help="publish status every N samples (default 10; 0: never)",
    )
    p.add_argument(
        "--idle-timeout-s",
        type=float,
        default=10.0,
        help="stop when no position frame arrived for this long (default 10)",
    )
    p.add_argument(
        "--position-timeout-s",
        type=float,
        default=ControllerSafety().position_timeout_s,
        help="no valid position for this long -> FAULT and the safe command (default "
        f"{ControllerSafety().position_timeout_s:g} s). A lockstep emulator is not real time: "
        "hil run --mode lockstep passes 10 s, so that the timeout only guards a dead peer",
    )
    p.add_argument("--out", default=None, help="directory for controller.json/.npz (default: none)")
    p.add_argument(
        "--record-samples",
        type=int,
        default=None,
        help="samples kept in the recording ring (default: the whole run with --duration-s, "
        "else the last 60 s); memory stays constant however long the controller runs",
    )
    p.add_argument(
        "--wait-for-go",
        action="store_true",
        help="after start-up, wait for a line on stdin before listening (a spare "
        "controller that takes over at a chosen moment)",
    )
    add_fault_options(p)
    add_wire_time_option(p)
    add_rig_options(p, "ideal")  # what the controller knows of its rig's timing and valves
    add_wait_options(add_rt_options(p))
    add_bus_options(p)


def cmd_controller(args: argparse.Namespace) -> int:
    from controller.trajectory import parse_trajectory

    codec = Codec(load_profile(args.profile))
    base = ControllerConfig()
    rig, valves, compensation = rig_from_args(args)
    config = dataclasses.replace(
        base,
        model=with_valves(base.model, valves),
        rig=rig,
        compensation=compensation,
        observer=dataclasses.replace(base.observer, discretisation=args.discretisation),
        supply=dataclasses.replace(base.supply, use_load_estimate=not args.no_load_estimate),
    )
    period = 1.0 / args.rate_hz
    ctrl = make_controller(args.controller, config, parse_trajectory(args.trajectory), period)
    samples = round(args.duration_s * args.rate_hz) if args.duration_s else None
    node = ControllerNode(
        ctrl,
        codec,
        period,
        samples=samples,
        status_every=args.status_every,
        safety=ControllerSafety(position_timeout_s=args.position_timeout_s),
        record_samples=args.record_samples,
    )
    out_dir = Path(args.out) if args.out else None
    rules = [r for r in parse_faults(args.faults, senders_for(codec)) if r.node == "controller"]
    bus_cfg = with_faults(
        bus_config_from_args(args),
        rules,
        args.fault_seed,
        out_dir / "faults_controller.json" if out_dir else None,
    )
    ids = {(m.frame_id, m.is_extended) for m in codec.messages("position")}
    ids |= {
        (m.frame_id, m.is_extended)
        for m in codec.messages("telemetry")
        if "valve_state" in m.fields
    }
    port = BusPort(
        open_bus(bus_cfg, can_filters=id_filters(ids)),
        wire_bitrate=bus_cfg.bitrate if args.wire_time else None,
    )
    log(
        f"hil controller: {args.controller.upper()} on {bus_cfg.describe()}, profile {args.profile}"
    )
    warm = warm_up(codec, ctrl)
    log(f"hil controller: compiled kernels ready in {warm:.2f} s (numba cache {jit_cache_dir()})")
    rt_opts = options_from_args(args)
    rt = apply_realtime(rt_opts)
    log(f"hil controller: real-time settings: {rt.describe()}")
    flag = _StopFlag()
    print(READY, flush=True)
    if args.wait_for_go:
        sys.stdin.readline()
        while port.recv(0.0) is not None:  # what queued up while waiting is old news
            pass
        log("hil controller: taking over now")
    why = "error"
    try:
        why = run_controller(
            node,
            port.send,
            port.recv,
            ControllerRunSettings(
                idle_timeout_s=args.idle_timeout_s,
                wait=args.wait,
                spin_s=args.spin_us * 1e-6,
                period_s=period,
            ),
            stop=lambda: flag.stop,
            idle=port.flush,
        )
    except HilError as exc:
        log(f"hil controller: {exc}")
        why = f"error: {exc}"
    finally:
        release_realtime(rt_opts)
        if args.out:
            out = Path(args.out)
            out.mkdir(parents=True, exist_ok=True)
            res = node.result()
            res.update(
                {
                    "stopped": why,
                    "bus": port.stats(),
                    "controller": args.controller,
                    "realtime": rt.as_dict(),
                    "first_seen": node.first_seen,
                    "compile_s": warm,
                }
            )
            _write_npz(out / "controller.npz", node.arrays())
            _write_json(out / "controller.json", res)
        port.close()
    log(f"hil controller: stopped ({why}) after {node.answered} samples")
    return 0 if not why.startswith("error") else 1


# --------------------------------------------------------------------------- hil run


def result_from_records(
    name: str,
    scenario: Scenario,
    plant: dict[str, np.ndarray],
    ctrl: dict[str, np.ndarray],
    pres: dict[str, Any],
) -> SimResult:
    """A SimResult from the emulator's and the controller's records of the same samples."""
    n = len(plant["t_s"])
    ccols = {c: np.full(n, np.nan) for c in CONTROLLER_SERIES}
    k = ctrl["k"].astype(int)
    ok = (k >= 0) & (k < n)
    for c in CONTROLLER_SERIES:
        ccols[c][k[ok]] = ctrl[c][ok]
    # the reference for samples the controller never saw, so that the error is still defined
    missing = np.isnan(ccols["yd_m"])
    if missing.any():
        ccols["yd_m"][missing] = [
            scenario.trajectory.reference(float(t))[0] for t in plant["t_s"][missing]
        ]
    pcols = {c: plant[c] for c in PLANT_SERIES}
    return SimResult(
        controller=name.upper(),
        scenario=dataclasses.replace(scenario, duration_s=n / scenario.rate_hz),
        series=merge_series(pcols, ccols),
        energy_j=pres["energy_j"],
        kinetic_change_j=pres["kinetic_change_j"],
        steps_total=n * scenario.integrator.substeps(scenario.period_s),
    )


def load_run(
    directory: Path, name: str, scenario: Scenario
) -> tuple[SimResult, dict[str, Any], dict[str, Any], dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Rebuild a SimResult from what the emulator and the controller wrote."""
    try:
        plant = dict(np.load(directory / "plant.npz"))
        ctrl = dict(np.load(directory / "controller.npz"))
        pres = json.loads((directory / "plant.json").read_text())
        cres = json.loads((directory / "controller.json").read_text())
    except (OSError, ValueError) as exc:
        raise HilError(f"incomplete results in {directory}: {exc}") from exc
    return result_from_records(name, scenario, plant, ctrl, pres), pres, cres, plant, ctrl


def run_inprocess(
    name: str,
    scenario: Scenario,
    profile: str = "default",
    mode: str = "lockstep",
    interface: str = "virtual",
    channel: str | None = None,
    config: ControllerConfig | None = None,
) -> tuple[SimResult, PlantEmulator, ControllerNode]:
    """Emulator and controller in one process (two threads) on a python-can bus.

    The same participants and runners as the two processes; for tests and notebooks.
    """
    import uuid

    import can

    config = config or ControllerConfig()
    channel = channel or f"hil-{uuid.uuid4().hex[:8]}"
    plant_codec = Codec(load_profile(profile))
    ctrl_codec = Codec(load_profile(profile))
    emu = PlantEmulator(scenario, plant_codec, config=config)
    ctrl = make_controller(name, config, scenario.trajectory, scenario.period_s)
    safety = ControllerSafety(position_timeout_s=0.02 if mode == "realtime" else 10.0)
    node = ControllerNode(
        ctrl, ctrl_codec, scenario.period_s, samples=scenario.samples, safety=safety
    )
    plant_port = BusPort(can.Bus(interface=interface, channel=channel))
    ids = {(m.frame_id, m.is_extended) for m in ctrl_codec.messages("position")}
    ctrl_port = BusPort(can.Bus(interface=interface, channel=channel, can_filters=id_filters(ids)))
    warm_up(plant_codec, ctrl)
    errors: list[BaseException] = []

    def serve() -> None:
        try:
            run_controller(
                node,
                ctrl_port.send,
                ctrl_port.recv,
                ControllerRunSettings(idle_timeout_s=5.0, startup_timeout_s=10.0),
                idle=ctrl_port.flush,
            )
        except BaseException as exc:  # surfaced to the caller below
            errors.append(exc)

    thread = threading.Thread(target=serve, name="hil-controller", daemon=True)
    thread.start()
    try:
        run_plant(
            emu,
            plant_port.send,
            plant_port.recv_stamped,
            PlantRunSettings(mode=mode, start_delay_s=0.05),
            after_sample=plant_port.flush,
        )
        thread.join(10.0)
    finally:
        plant_port.close()
        ctrl_port.close()
    if errors:
        raise errors[0]
    result = result_from_records(name, scenario, emu.arrays(), node.arrays(), emu.result())
    return result, emu, node


def _terminate(proc: subprocess.Popen[Any] | None, grace_s: float = 5.0) -> None:
    if proc is None or proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)


def _python_args() -> list[str]:
    return [sys.executable, "-m", "hil"]


def run_one(
    name: str,
    args: argparse.Namespace,
    bus_cfg: BusConfig,
    scenario: Scenario,
    out: Path,
    extra_plant: Sequence[str] = (),
) -> Path:
    """Start controller and emulator for one controller; returns the directory they wrote."""
    sub = out / name.upper()
    sub.mkdir(parents=True, exist_ok=True)
    for stale in ("plant.json", "plant.npz", "controller.json", "controller.npz"):
        (sub / stale).unlink(missing_ok=True)
    common = [
        "--rate-hz",
        f"{scenario.rate_hz!r}",
        "--duration-s",
        f"{scenario.duration_s!r}",
        "--trajectory",
        args.trajectory,
        "--profile",
        args.profile,
        "--discretisation",
        args.discretisation,
        "--rt-priority",
        str(args.rt_priority),
        "--gc",
        args.gc,
        "--timer-slack-us",
        f"{getattr(args, 'timer_slack_us', 1.0):g}",
        *rig_args(args),
        "--wait",
        getattr(args, "wait", "block"),
        "--spin-us",
        f"{getattr(args, 'spin_us', 100.0):g}",
        *bus_cfg.as_args(),
    ]
    if args.no_load_estimate:
        common.append("--no-load-estimate")
    if args.mlock:
        common.append("--mlock")
    if args.wire_time:
        common.append("--wire-time")
    if getattr(args, "faults", None):
        common += ["--faults", args.faults, "--fault-seed", str(args.fault_seed)]
    ctrl_cmd = [
        *_python_args(),
        "controller",
        "--controller",
        name,
        "--out",
        str(sub),
        "--idle-timeout-s",
        "5" if args.mode == "realtime" else "30",
        "--position-timeout-s",
        # lockstep is as slow as the machine makes it: the timeout then only guards a dead peer
        str(ControllerSafety().position_timeout_s) if args.mode == "realtime" else "10",
        *common,
    ]
    if args.controller_cpus:
        ctrl_cmd += ["--cpus", args.controller_cpus]
    plant_cmd = [
        *_python_args(),
        "plant",
        "--mode",
        args.mode,
        "--out",
        str(sub),
        "--plant",
        args.plant,
        "--pump-flow-lpm",
        str(args.pump_flow_lpm),
        "--max-step-s",
        str(args.max_step_s),
        "--initial-supply-bar",
        str(args.initial_supply_bar),
        "--catch-up",
        getattr(args, "catch_up", "slip"),
        "--log",
        str(sub / f"bus.{args.log_format}"),
        *common,
        *extra_plant,
    ]
    if args.no_disturbance:
        plant_cmd.append("--no-disturbance")
    if args.plant_cpus:
        plant_cmd += ["--cpus", args.plant_cpus]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    ctrl = plant = None
    spare: subprocess.Popen[str] | None = None
    children: list[subprocess.Popen[str]] = []
    kill_ctrl = getattr(args, "kill_controller_at", None)
    restart_ctrl = getattr(args, "restart_controller_at", None)
    kill_plant = getattr(args, "kill_plant_at", None)
    try:
        ctrl = _spawn(ctrl_cmd, children, stdout=subprocess.PIPE, env=env)
        _wait_ready(ctrl, timeout_s=180.0)
        if restart_ctrl is not None:  # started now, so that it is ready when it is needed
            spare_cmd = [*ctrl_cmd, "--wait-for-go"]
            spare_cmd[spare_cmd.index("--out") + 1] = str(sub / "restarted")
            spare = _spawn(
                spare_cmd, children, stdout=subprocess.PIPE, stdin=subprocess.PIPE, env=env
            )
            _wait_ready(spare, timeout_s=180.0)
        plant = _spawn(plant_cmd, children, env=env, stdout=subprocess.PIPE)
        t_start = _wait_t0(plant, timeout_s=180.0)
        # lockstep is as slow as the machine: inside a software-emulated VM 0.5 s took a minute
        slack = (
            60.0 + 20.0 * scenario.duration_s
            if args.mode == "realtime"
            else 180.0 + 240.0 * scenario.duration_s
        )
        actions = sorted(
            (t, what)
            for t, what in (
                (kill_ctrl, "kill_controller"),
                (restart_ctrl, "restart"),
                (kill_plant, "kill_plant"),
            )
            if t is not None
        )
        rc = None
        for t_act, what in actions:
            while plant.poll() is None and time.monotonic() < t_start + t_act:
                time.sleep(0.001)  # a process fault at a wall-clock instant of the scenario
            log(f"hil run: process fault at t = {time.monotonic() - t_start:.3f} s: {what}")
            if what == "kill_controller":
                ctrl.kill()
            elif what == "kill_plant":
                plant.kill()
            elif what == "restart" and spare is not None and spare.stdin is not None:
                spare.stdin.write("go\n")
                spare.stdin.flush()
        try:
            rc = plant.wait(slack)
        except subprocess.TimeoutExpired:
            raise HilError(f"the emulator did not finish within {slack:g} s") from None
        for proc in (ctrl, spare):
            if proc is not None:
                try:
                    proc.wait(15.0)
                except subprocess.TimeoutExpired:
                    _terminate(proc)
        if rc != 0 and kill_plant is None:
            raise HilError(f"the emulator failed (exit {rc}); see its messages above")
    finally:
        for proc in (plant, *children):  # the emulator first: it writes its results on SIGTERM
            _terminate(proc)
    return sub


def _wait_t0(proc: subprocess.Popen[str], timeout_s: float) -> float:
    """The emulator's sample-0 time (monotonic seconds), from its first line on stdout."""
    deadline = time.monotonic() + timeout_s
    assert proc.stdout is not None
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if line.startswith(PLANT_T0):
            return int(line.split()[1]) / 1e9
        if not line and proc.poll() is not None:
            raise HilError(f"the emulator exited before it started (exit {proc.returncode})")
    raise HilError(f"the emulator did not start within {timeout_s:g} s")


def _wait_ready(proc: subprocess.Popen[str], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    assert proc.stdout is not None
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if line.strip() == READY:
            return
        if not line and proc.poll() is not None:
            raise HilError(f"the controller exited before it was ready (exit {proc.returncode})")
    raise HilError(f"the controller was not ready within {timeout_s:g} s")


def cmd_run(args: argparse.Namespace) -> int:
    from hil import plots
    from hil.bus import free_udp_port
    from hil.report import build_summary, format_table, write_summary, write_timeseries
    from hil.scenario_args import parse_controllers, prepare_out
    from hil.timing import bus_section, format_bus, timing_section

    scenario, _ = scenario_from_args(args)
    names = parse_controllers(args.controllers)
    out = prepare_out(args.out)
    bus_cfg = bus_config_from_args(args, udp_port=free_udp_port())
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, _raise_interrupted)  # SIGINT raises KeyboardInterrupt
    log(
        f"hil run: {', '.join(n.upper() for n in names)}, {args.mode}, {scenario.rate_hz:g} Hz, "
        f"{scenario.duration_s:g} s, profile {args.profile}; bus: {bus_cfg.describe()}"
    )
    results = []
    extras: dict[str, Any] = {"controllers": {}}
    t0 = time.perf_counter()
    for i, name in enumerate(names):
        log(f"[{i + 1}/{len(names)}] {name.upper()}")
        sub = run_one(name, args, bus_cfg, scenario, out)
        result, pres, cres, plant, ctrl = load_run(sub, name, scenario)
        results.append(result)
        timing = timing_section(plant, ctrl, pres, scenario, cres)
        warning = host_warning(result.controller, timing, args.mode)
        if warning:
            log(warning)
        extras["controllers"][result.controller] = {
            "bus": bus_section(bus_cfg, pres, cres, scenario),
            "timing": timing,
            "plant_counters": pres.get("counters", {}),
            "controller_counters": cres.get("counters", {}),
            "dir": str(sub),
        }
    summary = build_summary(
        results,
        {
            "mode": args.mode,
            "profile": args.profile,
            "interface": bus_cfg.interface,
            "channel": bus_cfg.channel,
            "wire_quantisation": True,
            **rig_settings(args),
        },
    )
    for name, extra in extras["controllers"].items():
        summary["controllers"][name]["bus"] = extra["bus"]
        summary["controllers"][name]["timing"] = extra["timing"]
        summary["controllers"][name]["counters"] = {
            "plant": extra["plant_counters"],
            "controller": extra["controller_counters"],
        }
    first = next(iter(extras["controllers"].values()))
    summary["bus"] = (
        first["bus"]
        if len(extras["controllers"]) == 1
        else {
            **first["bus"],
            "per_controller": {n: e["bus"] for n, e in extras["controllers"].items()},
        }
    )
    summary["timing"] = (
        first["timing"]
        if len(extras["controllers"]) == 1
        else {
            **first["timing"],
            "per_controller": {n: e["timing"] for n, e in extras["controllers"].items()},
        }
    )
    write_summary(out / "summary.json", summary)
    write_timeseries(out, results)
    if not args.no_plots:
        plots.write_all(results, summary, out)
    print(format_table(summary))
    print(format_bus(summary))
    log(f"wrote {out / 'summary.json'} in {time.perf_counter() - t0:.1f} s")
    return 0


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


def add_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--mode",
        choices=MODES,
        default="realtime",
        help="realtime (wall clock, like a rig; default) or lockstep (deterministic)",
    )
    p.add_argument(
        "--profile",
        default="default",
        help="device profile: 'default', 'canopen' or a TOML path (default: default)",
    )
    p.add_argument(
        "--log-format",
        choices=("log", "blf", "asc"),
        default="log",
        help="bus log format: candump .log (default), BLF or ASC",
    )
    p.add_argument("--out", default="out/run", help="output directory (default out/run)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    add_wire_time_option(p)
    add_fault_options(p)
    g = p.add_argument_group("process faults (scenario seconds; realtime)")
    g.add_argument(
        "--kill-controller-at", type=float, default=None, help="SIGKILL the controller at this time"
    )
    g.add_argument(
        "--restart-controller-at",
        type=float,
        default=None,
        help="start a new controller at this time (it must re-arm)",
    )
    g.add_argument(
        "--kill-plant-at", type=float, default=None, help="SIGKILL the emulator at this time"
    )
    add_catch_up_option(p)
    add_wait_options(add_rt_options(p, pin=("--plant-cpus", "--controller-cpus")))  # both
    add_bus_options(p)


def controller_main(argv: Sequence[str] | None = None) -> int:
    from hil.cli import main

    return main(["controller", *(sys.argv[1:] if argv is None else argv)])


def plant_main(argv: Sequence[str] | None = None) -> int:
    from hil.cli import main

    return main(["plant", *(sys.argv[1:] if argv is None else argv)])
