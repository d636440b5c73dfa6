"""Command-line options shared by ``hil sim``, ``hil run`` and ``hil sweep``, and their parsing."""

from __future__ import annotations

import argparse
import dataclasses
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
from plant_emulator.params import BAR, LPM, NO_DISTURBANCE, PlantParams


def add_scenario_options(p: argparse.ArgumentParser, *, many_controllers: bool = True) -> None:
    """Options that describe the scenario (plant, trajectory, rate, duration)."""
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
        "--prv-tau-s",
        type=float,
        default=0.0,
        help="PRV first-order lag time constant in s (default 0: static ps = krv*u2)",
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
    plant = PlantParams(pump_flow_m3ps=args.pump_flow_lpm * LPM, prv_time_constant_s=args.prv_tau_s)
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
    )
    base = ControllerConfig()
    config = dataclasses.replace(
        base,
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
