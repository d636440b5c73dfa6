"""The emulator as a CANopen network: a CiA 406 sensor, two CiA 408 valves and the cylinder.

:class:`CanopenRig` is the application (pure: frames and time in, frames out): the three devices
of :mod:`hil.canopen.devices` on one bus, and the physics of :mod:`plant_emulator` driven by the
valves' outputs. :func:`run_rig` is its thin runner on any python-can bus; ``python -m
hil.canopen.plant`` the command line.

SYNC mode (the default; lockstep is SYNC mode with the master pacing the SYNCs). On SYNC k:

1. every valve applies the synchronous RPDOs received since SYNC k-1 (the CiA 408 state machine
   evaluates the control word, the setpoint is taken);
2. the sensor samples the cylinder position y(t_k); the valves' actual values are set;
3. the synchronous TPDOs go out (sensor first);
4. the physics integrates [t_k, t_k+1) with the valves' outputs of step 1.

A setpoint computed from sample k is received before SYNC k+1 and acts from t_k+1: exactly the
one-sample delay of ``hil sim --rig sync``. Plant time advances one SYNC period per SYNC (the
master is the time master); it starts (t = 0, the scenario's initial state) at the first SYNC at
which both valves are ACTIVE: before that the rod is held at its initial state (the valves are
disabled or hold, nothing is integrated), so a run's t = 0 is the controller's first sample.

Event mode: the sensor's cyclic timer (0x6200, TPDO1 event timer) paces the plant: before each
sensor TPDO the physics integrates the period since the last one, the valves' event-driven RPDO
setpoints taking effect at the first integrator sub-step boundary after they arrived.

The one-sample delay is the network's own: the rig options' command delays are not added again.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from controller.controllers import ControllerConfig
from hil.bus.config import add_bus_options, open_bus
from hil.bus.port import BusPort
from hil.canopen.cia406 import SensorGeometry
from hil.canopen.cia408 import ValveState
from hil.canopen.devices import Device, SensorDevice, ValveDevice
from hil.canopen.nmt import NmtState
from hil.canopen.profile import NetworkProfile, load_network_profile
from hil.core.clock import NS, Clock, MonotonicClock
from hil.core.errors import BusError, HilError
from hil.core.records import PlantRecorder
from hil.core.scenario import Scenario
from hil.core.signals import StopFlag
from hil.nodes.plant import warm_up
from hil.nodes.supervision import Counters
from hil.wire.types import Frame
from plant_emulator import kernels as plant_kernels
from plant_emulator.errors import ParameterError
from plant_emulator.hydraulics import params_array
from plant_emulator.jit import direct
from plant_emulator.model import N_POWER, POWER_INDEX
from plant_emulator.params import RigParams

READY = "HIL-CANOPEN-PLANT-READY"


def network_rig(rig: RigParams) -> RigParams:
    """The rig without command delays: on this network the SYNC latching is the delay."""
    return dataclasses.replace(
        rig, u1_delay_samples=0, u2_delay_samples=0, u1_delay_s=0.0, u2_delay_s=0.0
    )


class CylinderPlant:
    """The cylinder's physics, one period at a time, with the project's compiled kernels."""

    def __init__(self, scenario: Scenario, config: ControllerConfig | None = None) -> None:
        self.scenario = scenario
        self.model = scenario.model
        self.params = scenario.plant
        self.period_s = scenario.period_s
        self.n_sub = scenario.integrator.substeps(self.period_s)
        self.h = self.period_s / self.n_sub
        self.rig = scenario.rig
        self.x = np.array(
            self.model.initial_state(
                self.params, scenario.initial_supply_pressure_pa, scenario.initial_position_m
            ),
            dtype=np.float64,
        )
        self.kinetic0 = 0.5 * self.params.mass_kg * float(self.x[1]) ** 2
        self.energy = np.zeros(N_POWER)
        self._pp = params_array(self.params)
        self._advance = plant_kernels.advance_substeps
        self.k = 0
        self.capacity = scenario.samples
        self.recorder = PlantRecorder(self.capacity, self.model, self.params)
        self.compute_ns = np.zeros(self.capacity, dtype=np.int64)
        self._scenario_energy: np.ndarray | None = None
        self._scenario_kinetic: float | None = None

    @property
    def t_s(self) -> float:
        return self.k * self.period_s

    def sensor_position_m(self) -> float:
        """What the sensor element measures now (the rig's noise and quantum; the CiA 406 step
        comes after)."""
        r = self.rig
        y = float(self.x[0])
        if r.sensor_noise_m or r.sensor_quantum_m:
            y = float(
                plant_kernels.sensor_reading(
                    y, self.k, r.sensor_noise_m, r.sensor_quantum_m, r.sensor_seed
                )
            )
        return y

    def spool_v(self, u1_v: float) -> float:
        """The spool position (in volts of command): the spool state, or the command itself."""
        return float(self.x[5]) if self.params.spool_bandwidth_hz > 0.0 else u1_v

    def supply_pressure_pa(self, u2_v: float) -> float:
        """The supply pressure: the PRV's lagged state, or its static characteristic."""
        if self.params.prv_time_constant_s > 0.0:
            return float(self.x[4])
        return self.params.supply_pressure_command_pa(u2_v)

    def advance(self, segments: Sequence[tuple[int, float, float]]) -> None:
        """Integrate [t_k, t_k+1): ``segments`` = [(first sub-step, u1, u2), ...] from sub-step 0."""
        k, t0 = self.k, self.k * self.period_s
        start = time.perf_counter_ns()
        rec = k < self.capacity
        if rec:
            self.recorder.t[k] = t0
            self.recorder.states[k] = self.x
        for i, (j0, u1, u2) in enumerate(segments):
            j1 = segments[i + 1][0] if i + 1 < len(segments) else self.n_sub
            if j1 > j0:
                self._advance(
                    self.model.model_id, t0, j0, j1, self.x, u1, u2, self._pp, self.h, self.energy
                )
                if self._advance is plant_kernels.advance_substeps:  # compiled now: its entry
                    self._advance = direct(plant_kernels.advance_substeps)
        if rec:
            self.recorder.u[k, 0], self.recorder.u[k, 1] = segments[-1][1], segments[-1][2]
            self.compute_ns[k] = time.perf_counter_ns() - start
        self.k += 1
        if self.k == self.capacity:  # the scenario's energy, before any interval after it
            self._scenario_energy = self.energy.copy()
            self._scenario_kinetic = 0.5 * self.params.mass_kg * float(self.x[1]) ** 2

    def arrays(self) -> dict[str, np.ndarray]:
        n = min(self.k, self.capacity)
        out: dict[str, np.ndarray] = dict(self.recorder.columns(n))
        out["plant_compute_ns"] = self.compute_ns[:n]
        return out

    def result(self) -> dict[str, Any]:
        """Energies and kinetic change over the scenario's samples (the recorded ones); the
        intervals integrated after them (a safe stop's) are in ``energy_total_j``."""
        e = self._scenario_energy if self._scenario_energy is not None else self.energy
        kin = self._scenario_kinetic
        if kin is None:
            kin = 0.5 * self.params.mass_kg * float(self.x[1]) ** 2
        return {
            "samples": self.k,
            "recorded": min(self.k, self.capacity),
            "energy_j": {name: float(e[i]) for name, i in POWER_INDEX.items()},
            "kinetic_change_j": kin - self.kinetic0,
            "energy_total_j": {name: float(self.energy[i]) for name, i in POWER_INDEX.items()},
        }


class CanopenRig:
    """The emulated network: three CANopen devices and the cylinder (see the module docstring)."""

    def __init__(
        self,
        profile: NetworkProfile,
        scenario: Scenario,
        config: ControllerConfig | None = None,
        timing: str = "sync",
        geometry: SensorGeometry | None = None,
    ) -> None:
        if timing not in ("sync", "event", "lockstep"):
            raise ParameterError(f"timing must be sync, event or lockstep, got {timing!r}")
        period_us = round(scenario.period_s * 1e6)
        if period_us != profile.sync_period_us:
            raise ParameterError(
                f"the plant's period ({period_us} us, --rate-hz) must be the network's SYNC period "
                f"({profile.sync_period_us} us in {profile.path.name})"
            )
        self.profile = profile
        self.timing = "event" if timing == "event" else "sync"
        self.scaling = profile.scaling
        scenario = dataclasses.replace(scenario, rig=network_rig(scenario.rig))
        self.scenario = scenario
        n = profile.nodes
        zero = profile.scaling.position_zero_m
        self.sensor = SensorDevice(
            n["sensor"].eds, n["sensor"].node_id, geometry or SensorGeometry(zero_m=zero), "sensor"
        )
        self.dv = ValveDevice(
            n["directional_valve"].eds,
            n["directional_valve"].node_id,
            0x6300,
            (1, 2),
            "directional valve",
        )
        self.pv = ValveDevice(
            n["pressure_valve"].eds, n["pressure_valve"].node_id, 0x6380, (3, 4), "pressure valve"
        )
        self.devices: tuple[Device, ...] = (self.sensor, self.dv, self.pv)
        self.plant = CylinderPlant(scenario, config)
        self.params = scenario.plant
        self.running = False
        self.started_at_sync: int | None = None
        self.syncs = 0
        self.counters = Counters()
        self.events: list[tuple[int, str]] = []
        self._u = self.outputs()
        # event mode: output changes inside the current plant interval (wall ns, u1, u2)
        self._tick_ns: int | None = None
        self._changes: list[tuple[int, float, float]] = []
        self._u_at_tick = self._u

    # ------------------------------------------------------------ the valves' outputs in SI
    def outputs(self) -> tuple[float, float]:
        """(u1 V, u2 V) the valves apply now; a disabled output stage is u1 = 0 (spring-centred
        spool) and the PRV at its minimum."""
        raw1 = self.dv.output_raw()
        raw2 = self.pv.output_raw()
        u1 = 0.0 if raw1 is None else self.scaling.spool_v(raw1)
        if raw2 is None:
            u2 = self.params.u2_min_v
        else:
            u2 = self.params.u2_for_pressure_v(self.scaling.pressure_pa(raw2))
        return u1, u2

    @property
    def both_active(self) -> bool:
        return self.dv.valve_state == ValveState.ACTIVE and self.pv.valve_state == ValveState.ACTIVE

    def _event(self, now_ns: int, what: str) -> None:
        if len(self.events) < 1000:
            self.events.append((now_ns, what))

    def _sample(self, u: tuple[float, float]) -> None:
        self.sensor.sample(self.plant.sensor_position_m())
        self.dv.set_actual(self.scaling.spool_raw(self.plant.spool_v(u[0])))
        self.pv.set_actual(self.scaling.pressure_raw(self.plant.supply_pressure_pa(u[1])))

    def warm_up(self) -> float:
        """Compile (or load) every kernel the loop calls, before the first frame; seconds."""
        t0 = time.perf_counter()
        warm_up()
        plant_kernels.sensor_reading(0.0, 0, 1e-7, 1e-6, 0)
        return time.perf_counter() - t0

    # ------------------------------------------------------------ frames in
    def power_on(self, now_ns: int) -> list[Frame]:
        out: list[Frame] = []
        for d in self.devices:
            out += d.power_on(now_ns)
        self._sample(self.outputs())
        return out

    def on_frame(self, frame: Frame, now_ns: int) -> list[Frame]:
        if frame.is_extended_id:
            self.counters.add("ignored_extended_frames")
            return []
        sync_devices = [d for d in self.devices if d.sync_cob_id == frame.arbitration_id]
        out: list[Frame] = []
        for d in self.devices:
            if d not in sync_devices:
                out += d.on_frame(frame, now_ns)
        if sync_devices:
            out += self._on_sync(frame, sync_devices, now_ns)
        elif self.timing == "event":
            self._note_change(now_ns)
        return out

    def _on_sync(self, frame: Frame, devices: list[Device], now_ns: int) -> list[Frame]:
        devices = [d for d in devices if d.sync_ok(frame.data)]
        out: list[Frame] = []
        for d in devices:
            out += d.sync_latch(now_ns)
        self.syncs += 1
        if self.timing == "event":
            self._note_change(now_ns)
            for d in devices:
                out += d.sync_transmit(now_ns)
            return out
        u = self.outputs()
        if not self.running and self.both_active:
            self.running = True
            self.started_at_sync = self.syncs
            self._event(
                now_ns, f"plant time starts (t = 0) at SYNC {self.syncs}: both valves ACTIVE"
            )
        self._sample(u)
        # sensor first: the loop wakes on its TPDO
        for d in devices:
            out += d.sync_transmit(now_ns)
        if self.running:
            self.plant.advance([(0, u[0], u[1])])
        self._u = u
        return out

    # ------------------------------------------------------------ event mode
    def _note_change(self, now_ns: int) -> None:
        u = self.outputs()
        if u != self._u:
            self._changes.append((now_ns, u[0], u[1]))
            self._u = u
        if not self.running and self.both_active:
            self.running = True
            self._event(now_ns, "plant time starts (t = 0): both valves ACTIVE")

    def _event_tick(self, now_ns: int) -> None:
        """Event mode, before a sensor TPDO: integrate the period since the last one."""
        if not self.running:
            self._tick_ns = None
            self._changes.clear()
            return
        if self._tick_ns is not None:
            h_ns = self.plant.h * NS
            u0 = self._u_at_tick
            segments = [(0, u0[0], u0[1])]
            for t, u1, u2 in self._changes:
                j = max(0, math.ceil((t - self._tick_ns) / h_ns - 1e-9))
                if j >= self.plant.n_sub:
                    continue  # arrived after this interval's end: next one
                if segments[-1][0] == j:
                    segments[-1] = (j, u1, u2)
                else:
                    segments.append((j, u1, u2))
            self.plant.advance(segments)
        self._tick_ns = now_ns
        self._changes.clear()
        self._u_at_tick = self._u

    # ------------------------------------------------------------ timers
    def poll(self, now_ns: int) -> list[Frame]:
        out: list[Frame] = []
        if self.timing == "event" and self.sensor.state == NmtState.OPERATIONAL:
            nxt = self.sensor.pdo.next_deadline_ns()
            if nxt is not None and now_ns >= nxt:
                self._event_tick(now_ns)
                self._sample(self._u)
        for d in self.devices:
            out += d.poll(now_ns)
        if self.timing == "event":
            self._note_change(now_ns)
        return out

    def next_deadline_ns(self) -> int | None:
        due = [d.next_deadline_ns() for d in self.devices]
        known = [t for t in due if t is not None]
        return min(known) if known else None

    # ------------------------------------------------------------ results
    def device_report(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for d in self.devices:
            entry: dict[str, Any] = {
                "node_id": d.node_id,
                "nmt_state": d.state.name,
                "counters": dict(d.counters.counts),
                "events": [[t, w] for t, w in d.events],
                "emcy": [[t, f"0x{c:04X}"] for t, c in d.emcy_log],
                "sdo_requests": d.sdo.requests,
                "sdo_aborts": d.sdo.aborts_sent,
                "sdo_malformed": d.sdo.malformed,
            }
            if isinstance(d, ValveDevice):
                entry["valve_state"] = d.valve_state.name
                entry["fault_reason"] = d.fault_reason
            out[d.name] = entry
        return out

    def result(self) -> dict[str, Any]:
        return {
            **self.plant.result(),
            "timing": self.timing,
            "syncs": self.syncs,
            "started_at_sync": self.started_at_sync,
            "counters": dict(self.counters.counts),
            "events": [[t, w] for t, w in self.events],
            "devices": self.device_report(),
        }


# --------------------------------------------------------------------------- runner


def run_rig(
    rig: CanopenRig,
    port: BusPort,
    clock: Clock | None = None,
    stop: Callable[[], bool] = lambda: False,
    idle_timeout_s: float = 10.0,
    done_idle_s: float = 2.0,
    max_wall_s: float | None = None,
    on_ready: Callable[[], None] | None = None,
) -> str:
    """Serve the bus until told to stop (returns why): power on (three boot-ups), then per frame
    or timer: the rig's answer on the bus. Ends ``done_idle_s`` after the last SYNC once the
    scenario's samples are done, or after ``idle_timeout_s`` without any frame."""
    clock = clock or MonotonicClock()
    rig.warm_up()
    start = clock.now_ns()
    for f in rig.power_on(start):
        port.send(f)
    if on_ready is not None:
        on_ready()  # the devices are up: a master may start now
    last_rx = last_sync = start
    while True:
        if stop():
            return "stopped"
        now = clock.now_ns()
        if max_wall_s is not None and now - start > max_wall_s * NS:
            return "max_wall"
        if now - last_rx > idle_timeout_s * NS:
            return "idle"
        if rig.plant.k >= rig.plant.capacity and now - last_sync > done_idle_s * NS:
            return "done"
        deadline = rig.next_deadline_ns()
        timeout = 0.05 if deadline is None else min(0.05, max(0.0, (deadline - now) / NS))
        got = port.recv_stamped(timeout)
        now = clock.now_ns()
        out: list[Frame] = []
        if got is not None:
            frame = got[0]
            last_rx = now
            if frame.arbitration_id == rig.sensor.sync_cob_id:
                last_sync = now
            out = rig.on_frame(frame, now)
            deadline = rig.next_deadline_ns()
        if deadline is not None and now >= deadline:  # timers only when one is due
            out += rig.poll(now)
        for f in out:
            port.send(f)
        port.flush()


# --------------------------------------------------------------------------- command line


def add_options(p: argparse.ArgumentParser) -> None:
    from hil.apps.scenario_options import add_scenario_options

    p.add_argument("--profile", default="cia408", help="network profile: 'cia408' or a TOML path")
    p.add_argument(
        "--timing",
        choices=("sync", "event", "lockstep"),
        default=None,
        help="sync: the master's SYNC paces the plant (default: the profile's); lockstep: the same "
        "on the emulator's side (the master paces SYNC by its loop); event: the sensor's cyclic timer",
    )
    p.add_argument("--out", default="out/canopen-plant", help="directory for plant.json/.npz")
    p.add_argument(
        "--log", default=None, help="bus log file (.log candump, .blf, .asc; default OUT/bus.log)"
    )
    p.add_argument("--no-log", action="store_true", help="do not record the bus")
    p.add_argument(
        "--idle-timeout-s", type=float, default=10.0, help="stop after this long without any frame"
    )
    p.add_argument(
        "--done-idle-s",
        type=float,
        default=2.0,
        help="once the scenario is done: stop after this long without SYNC",
    )
    p.add_argument(
        "--max-wall-s", type=float, default=None, help="stop after this long in any case"
    )
    add_scenario_options(p, many_controllers=False, default_rig="sync")
    add_bus_options(p)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m hil.canopen.plant",
        description="The emulator as a CANopen network: CiA 406 position sensor (node 5), CiA 408 "
        "directional valve (16) and pressure valve (17) on any python-can bus, with the cylinder's "
        "physics driven by the valves (hil plant --profile cia408).",
    )
    add_options(p)
    args = p.parse_args(argv)
    stop = StopFlag()
    try:
        from hil.apps.scenario_options import scenario_from_args
        from hil.bus.config import bus_config_from_args

        profile = load_network_profile(args.profile)
        scenario, config = scenario_from_args(args)
        timing = args.timing or profile.timing
        rig = CanopenRig(profile, scenario, config, timing)
        cfg = bus_config_from_args(args)
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        log_path = None if args.no_log else (Path(args.log) if args.log else out / "bus.log")
        port = BusPort(
            open_bus(cfg),
            record=not args.no_log,
            channel_name=cfg.channel or "can0",
            log_path=log_path,
        )
    except (HilError, OSError) as exc:
        print(f"hil.canopen.plant: error: {exc}", file=sys.stderr)
        return 2
    print(
        f"hil.canopen.plant: {cfg.describe()}, profile {profile.name}, timing {timing}, nodes "
        f"{profile.node_ids}, {scenario.rate_hz:g} Hz, {scenario.duration_s:g} s",
        file=sys.stderr,
    )
    status = "error"
    try:
        status = run_rig(
            rig,
            port,
            stop=stop,
            idle_timeout_s=args.idle_timeout_s,
            done_idle_s=args.done_idle_s,
            max_wall_s=args.max_wall_s,
            on_ready=lambda: print(READY, flush=True),
        )
    except BusError as exc:
        status = f"error: {exc}"
        print(f"hil.canopen.plant: {status}", file=sys.stderr)
    finally:
        doc = {
            **rig.result(),
            "status": status,
            "profile": str(profile.path),
            "bus": port.stats(),
            "bus_config": cfg.describe(),
        }
        port.close()
        doc["log"] = None if log_path is None else str(log_path)
        (out / "plant.json").write_text(json.dumps(doc, indent=1, default=str))
        np.savez_compressed(out / "plant.npz", allow_pickle=False, **rig.plant.arrays())
    print(f"hil.canopen.plant: {status}; {rig.plant.k} samples; results in {out}", file=sys.stderr)
    return 0 if status in ("done", "stopped", "idle") else 1


if __name__ == "__main__":
    raise SystemExit(main())
