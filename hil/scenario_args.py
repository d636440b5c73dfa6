"""Command-line options shared by ``hil sim``, ``hil run`` and ``hil sweep``, and their parsing."""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from controller.controllers import CONTROLLER_NAMES, ControllerConfig
from controller.observer import DISCRETISATIONS
from controller.trajectory import parse_trajectory
from hil.sim import DEFAULT_RATE_HZ, PAPER_DURATION_S, Scenario, SimResult, simulate
from plant_emulator.errors import ParameterError
from plant_emulator.integrator import DEFAULT_MAX_STEP_S, IntegratorSettings
from plant_emulator.params import BAR, LPM, NO_DISTURBANCE, PlantParams, RigParams


def add_scenario_options(
    p: argparse.ArgumentParser, *, many_controllers: bool = True, default_rig: str = "ideal"
) -> None:
    """Options that describe the scenario (plant, trajectory, rate, duration, rig)."""
    add_rig_options(p, default_rig)
    if many_controllers:
        p.add_argument(
            "--controllers",
            default="all",
            help="comma-separated subset of pid,smc,ofc,ofdc,ofdesc, or 'all' (default: all)",
        )
    p.add_argument(
        "--plant",
        choices=("physical", "reduced"),
        default="physical",
        help="plant model: 'physical' (independent p1, p2; default) or 'reduced' "
        "(the paper's eqs 8-11)",
    )
    p.add_argument(
        "--rate-hz",
        type=float,
        default=DEFAULT_RATE_HZ,
        help=f"controller sample rate in Hz (default {DEFAULT_RATE_HZ:g})",
    )
    p.add_argument(
        "--duration-s",
        type=float,
        default=PAPER_DURATION_S,
        help=f"simulated time in s (default {PAPER_DURATION_S:g}, the paper's scenario)",
    )
    p.add_argument(
        "--trajectory",
        default="sine",
        help="reference: 'sine[:amplitude_m=0.1,omega_radps=2]', "
        "'p2p[:start_m=0,end_m=0.1,t_start_s=0.5,duration_s=2]' or "
        "'cycle[:amplitude_m=0.08,duration_s=1.5,dwell_s=0.5]' (default: the paper's "
        "0.1 sin 2t)",
    )
    p.add_argument(
        "--pump-flow-lpm",
        type=float,
        default=5.0,
        help="fixed pump flow for the energy accounting (default 5, the paper's)",
    )
    p.add_argument(
        "--no-disturbance",
        action="store_true",
        help="switch off the paper's d1 = 2 sin(pi t), d2 = 5.0868 sin t",
    )
    p.add_argument(
        "--discretisation",
        choices=DISCRETISATIONS,
        default="exact",
        help="observer discretisation: 'exact' (default; stable at any rate) or "
        "'euler' (forward Euler, unstable below ~2.1 kHz)",
    )
    p.add_argument(
        "--no-load-estimate",
        action="store_true",
        help="OFDESC: leave the NDO's d1 estimate out of the supply pressure law (see README)",
    )
    p.add_argument(
        "--max-step-s",
        type=float,
        default=DEFAULT_MAX_STEP_S,
        help=f"plant integrator's largest sub-step in s (default {DEFAULT_MAX_STEP_S:g})",
    )
    p.add_argument(
        "--initial-supply-bar",
        type=float,
        default=50.0,
        help="supply pressure that sets the initial chamber pressures (default 50)",
    )


#: Named sets of rig dynamics (docs/rig-compensation.md); each option below overrides its value.
RIG_PROFILES: dict[str, dict[str, float]] = {
    "ideal": {},  # the paper's idealisation: nothing between the controller and the cylinder
    "sync": {"command_delay_samples": 1},  # a CANopen valve in SYNC mode: one sample late
    "realistic": {  # SYNC valves, a proportional spool, a relief valve with its lag, a sensor
        "command_delay_samples": 1,
        "spool_bandwidth_hz": 80.0,
        "spool_damping": 0.7,
        "spool_rate_limit_v_per_s": 1000.0,
        "prv_tau_s": 0.01,
        "sensor_noise_m": 2e-7,
        "sensor_quantum_m": 1e-6,
    },
}
_RIG_DEFAULTS: dict[str, float] = {
    "command_delay_samples": 0,
    "command_delay_s": 0.0,
    "spool_bandwidth_hz": 0.0,
    "spool_damping": 0.7,
    "spool_rate_limit_v_per_s": math.inf,
    "prv_tau_s": 0.0,
    "sensor_noise_m": 0.0,
    "sensor_quantum_m": 0.0,
}


def add_rig_options(p: argparse.ArgumentParser, default_rig: str = "ideal") -> None:
    """The rig's dynamics: a named profile, and one option per value that overrides it."""
    g = p.add_argument_group(
        "rig dynamics (what a real valve/sensor network adds; docs/rig-compensation.md)"
    )
    g.add_argument(
        "--rig",
        choices=sorted(RIG_PROFILES),
        default=default_rig,
        help="named set: 'ideal' (the paper), 'sync' (both commands one sample late, as CANopen "
        "SYNC valves), 'realistic' (sync + an 80 Hz proportional spool with a rate limit, a "
        f"10 ms PRV lag, a 1 um sensor with 0.2 um noise) (default {default_rig})",
    )
    g.add_argument("--command-delay-samples", type=int, default=None,
                   help="both commands act this many samples late")  # fmt: skip
    g.add_argument("--command-delay-s", type=float, default=None,
                   help="and this much later still (s, rounded up to an integrator sub-step)")  # fmt: skip
    g.add_argument("--spool-bandwidth-hz", type=float, default=None,
                   help="PDV spool natural frequency, Hz (0: the spool follows u1 at once)")  # fmt: skip
    g.add_argument("--spool-damping", type=float, default=None, help="PDV spool damping ratio")
    g.add_argument("--spool-rate-limit-v-per-s", type=float, default=None,
                   help="PDV spool rate limit in volts of command per s (inf: none)")  # fmt: skip
    g.add_argument("--prv-tau-s", type=float, default=None,
                   help="PRV first-order lag time constant in s (0: static ps = krv*u2)")  # fmt: skip
    g.add_argument("--sensor-noise-m", type=float, default=None,
                   help="position sensor noise, standard deviation in m")  # fmt: skip
    g.add_argument("--sensor-quantum-m", type=float, default=None,
                   help="position sensor resolution in m (0: none; the wire's own comes after)")  # fmt: skip
    g.add_argument("--sensor-seed", type=int, default=0, help="seed of the sensor noise")
    g.add_argument(
        "--compensation",
        choices=("on", "off"),
        default="on",
        help="the rig-aware variants of OFC/OFDC/OFDESC (default on; on an ideal rig they are "
        "the paper's design exactly; off: the paper's design whatever the rig)",
    )


def rig_values(args: argparse.Namespace) -> dict[str, float]:
    """The rig's values: the profile's, overridden by every option given."""
    values = {**_RIG_DEFAULTS, **RIG_PROFILES[getattr(args, "rig", "ideal")]}
    for key in _RIG_DEFAULTS:
        given = getattr(args, key, None)
        if given is not None:
            values[key] = given
    return values


def rig_from_args(args: argparse.Namespace) -> tuple[RigParams, dict[str, float], bool]:
    """(transport and sensor, the plant's valve-dynamics fields, compensation on?)."""
    v = rig_values(args)
    n = int(v["command_delay_samples"])
    rig = RigParams(
        u1_delay_samples=n,
        u2_delay_samples=n,
        u1_delay_s=v["command_delay_s"],
        u2_delay_s=v["command_delay_s"],
        sensor_noise_m=v["sensor_noise_m"],
        sensor_quantum_m=v["sensor_quantum_m"],
        sensor_seed=int(getattr(args, "sensor_seed", 0)),
    )
    valves = {
        "spool_bandwidth_hz": v["spool_bandwidth_hz"],
        "spool_damping": v["spool_damping"],
        "spool_rate_limit_v_per_s": v["spool_rate_limit_v_per_s"],
        "prv_time_constant_s": v["prv_tau_s"],
    }
    return rig, valves, getattr(args, "compensation", "on") == "on"


def with_valves(p: PlantParams, valves: dict[str, float]) -> PlantParams:
    """``p`` with the valve-dynamics fields of :func:`rig_from_args`."""
    return dataclasses.replace(
        p,
        spool_bandwidth_hz=valves["spool_bandwidth_hz"],
        spool_damping=valves["spool_damping"],
        spool_rate_limit_v_per_s=valves["spool_rate_limit_v_per_s"],
        prv_time_constant_s=valves["prv_time_constant_s"],
    )


def rig_args(args: argparse.Namespace) -> list[str]:
    """Command-line options that give a child process the same rig (explicit values)."""
    v = rig_values(args)
    out = ["--rig", "ideal", "--sensor-seed", str(getattr(args, "sensor_seed", 0))]
    out += ["--compensation", getattr(args, "compensation", "on")]
    for key, value in v.items():
        out += [
            f"--{key.replace('_', '-')}",
            repr(value) if isinstance(value, float) else str(value),
        ]
    return out


def rig_settings(args: argparse.Namespace) -> dict[str, object]:
    """The rig as summary.json records it under ``settings``."""
    return {"rig": getattr(args, "rig", "ideal"), **rig_values(args),
            "compensation": getattr(args, "compensation", "on")}  # fmt: skip


def parse_controllers(spec: str) -> list[str]:
    """'all' or a comma-separated list, validated, in the paper's order."""
    if spec.strip().lower() == "all":
        return list(CONTROLLER_NAMES)
    names = [s.strip().lower() for s in spec.split(",") if s.strip()]
    bad = [n for n in names if n not in CONTROLLER_NAMES]
    if bad or not names:
        raise ParameterError(
            f"unknown controller(s) {bad or spec!r}; choose from {', '.join(CONTROLLER_NAMES)} or 'all'"
        )
    return [n for n in CONTROLLER_NAMES if n in names]


def scenario_from_args(args: argparse.Namespace) -> tuple[Scenario, ControllerConfig]:
    """Build the scenario and controller configuration; ParameterError on bad values."""
    rig, valves, compensation = rig_from_args(args)
    plant = with_valves(PlantParams(pump_flow_m3ps=args.pump_flow_lpm * LPM), valves)
    if args.no_disturbance:
        plant = dataclasses.replace(plant, disturbance=NO_DISTURBANCE)
    scenario = Scenario(
        trajectory=parse_trajectory(args.trajectory),
        duration_s=args.duration_s,
        rate_hz=args.rate_hz,
        plant_model=args.plant,
        plant=plant,
        integrator=IntegratorSettings(args.max_step_s),
        initial_supply_pressure_pa=args.initial_supply_bar * BAR,
        rig=rig,
    )
    base = ControllerConfig()
    config = dataclasses.replace(
        base,
        # the controller knows its rig's timing and valves (not the plant's other parameters)
        model=with_valves(base.model, valves),
        rig=rig,
        compensation=compensation,
        observer=dataclasses.replace(base.observer, discretisation=args.discretisation),
        supply=dataclasses.replace(base.supply, use_load_estimate=not args.no_load_estimate),
    )
    return scenario, config


def prepare_out(path: str) -> Path:
    out = Path(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ParameterError(f"cannot create output directory {out}: {exc}") from exc
    return out


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


class ProgressBar:
    """Progress of one long job on stderr: a bar redrawn in place on a terminal; on a pipe or a
    log file plain lines (a few milestones), never carriage-return frames."""

    def __init__(self, prefix: str, tty: bool | None = None, milestones: int = 4) -> None:
        self.prefix = prefix
        self.tty = sys.stderr.isatty() if tty is None else tty
        self._next = 1.0 / milestones
        self._step = 1.0 / milestones

    def update(self, frac: float) -> None:
        if self.tty:
            filled = int(frac * 20)
            print(
                f"\r{self.prefix} [{'#' * filled:<20}] {frac * 100:5.1f} %",
                end="",
                file=sys.stderr,
                flush=True,
            )
        elif frac >= self._next - 1e-9 and frac < 1.0:
            log(f"{self.prefix} {frac * 100:3.0f} %")
            while self._next <= frac + 1e-9:
                self._next += self._step

    def done(self, what: str) -> None:
        if self.tty:
            print(f"\r{self.prefix} {what}" + " " * 12, file=sys.stderr, flush=True)
        else:
            log(f"{self.prefix} {what}")


Job = tuple[str, Scenario, ControllerConfig, dict[str, Any]]


def _simulate_job(job: Job) -> SimResult:
    name, scenario, config, kwargs = job
    return simulate(name, scenario, config, **kwargs)


def run_many(
    jobs: Sequence[Job],
    workers: int,
    label: Callable[[Job], str],
) -> list[SimResult]:
    """Run simulations, in parallel when ``workers`` > 1, printing progress to stderr."""
    results: list[SimResult | None] = [None] * len(jobs)
    t0 = time.perf_counter()
    total = len(jobs)
    tty = sys.stderr.isatty()
    if workers <= 1 or total == 1:
        for i, job in enumerate(jobs):
            start = time.perf_counter()
            bar = ProgressBar(f"  [{i + 1}/{total}] {label(job):<28}", tty=tty)
            results[i] = simulate(job[0], job[1], job[2], progress=bar.update, **job[3])
            bar.done(f"done in {time.perf_counter() - start:6.2f} s")
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            futures = {pool.submit(_simulate_job, job): i for i, job in enumerate(jobs)}
            for done, fut in enumerate(as_completed(futures), start=1):
                i = futures[fut]
                results[i] = fut.result()
                log(
                    f"  [{done}/{total}] {label(jobs[i]):<28} done "
                    f"(elapsed {time.perf_counter() - t0:6.1f} s)"
                )
    return [r for r in results if r is not None]
