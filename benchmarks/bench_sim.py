"""Benchmark of the offline simulation: wall time of the paper's 10 s scenario per controller,
median controller step time, median plant step time. Prints a table and writes JSON.

Figures are medians over ``--repeats`` runs, measured with time.perf_counter in one process;
compare them as ratios within one run (the machines are shared and noisy).

    python benchmarks/bench_sim.py --out out/bench_sim.json
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import sys
import time
from pathlib import Path

from controller import CONTROLLER_NAMES, ControllerConfig, make_controller
from hil.sim import Scenario, simulate
from plant_emulator.integrator import advance
from plant_emulator.model import N_POWER


def step_times_us(name: str, scenario: Scenario, samples: int) -> list[float]:
    """Per-call time of controller.step along the scenario's own trajectory."""
    ctrl = make_controller(name, ControllerConfig(), scenario.trajectory, scenario.period_s)
    out = []
    for k in range(samples):
        t = k * scenario.period_s
        y = scenario.trajectory.reference(t)[0] + 1e-5 * math.sin(50 * t)
        t0 = time.perf_counter_ns()
        ctrl.step(t, y)
        out.append((time.perf_counter_ns() - t0) / 1e3)
    return out


def plant_times_us(scenario: Scenario, samples: int) -> list[float]:
    """Per-sample time of the plant integration (all sub-steps of one period)."""
    x = scenario.model.initial_state(scenario.plant, scenario.initial_supply_pressure_pa)
    energy = [0.0] * N_POWER
    out = []
    for k in range(samples):
        t = k * scenario.period_s
        u = (3.0 * math.sin(2 * t), 2.38)
        t0 = time.perf_counter_ns()
        x = advance(scenario.model, t, x, u, scenario.plant, scenario.period_s, scenario.integrator,
                    energy)
        out.append((time.perf_counter_ns() - t0) / 1e3)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3, help="runs per controller (default 3)")
    p.add_argument("--duration-s", type=float, default=10.0, help="scenario length (default 10)")
    p.add_argument("--rate-hz", type=float, default=1000.0, help="controller rate (default 1000)")
    p.add_argument("--out", default="out/bench_sim.json", help="JSON output path")
    args = p.parse_args(argv)
    sc = Scenario(duration_s=args.duration_s, rate_hz=args.rate_hz)
    results: dict[str, dict[str, float]] = {}
    print(f"{'controller':<10}{'wall s (median)':>18}{'x real time':>13}{'step us p50':>13}"
          f"{'step us p99':>13}", flush=True)
    for name in CONTROLLER_NAMES:
        walls = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            simulate(name, sc)
            walls.append(time.perf_counter() - t0)
        steps = sorted(step_times_us(name, sc, 5000))
        wall = statistics.median(walls)
        results[name.upper()] = {
            "wall_s_median": wall,
            "wall_s_all": walls,
            "real_time_factor": args.duration_s / wall,
            "controller_step_us_median": statistics.median(steps),
            "controller_step_us_p99": steps[int(0.99 * len(steps))],
        }
        r = results[name.upper()]
        print(f"{name.upper():<10}{wall:>18.2f}{r['real_time_factor']:>13.1f}"
              f"{r['controller_step_us_median']:>13.1f}{r['controller_step_us_p99']:>13.1f}",
              flush=True)
    plant = sorted(plant_times_us(sc, 3000))
    doc = {
        "settings": {"duration_s": args.duration_s, "rate_hz": args.rate_hz,
                     "repeats": args.repeats, "substeps": sc.integrator.substeps(sc.period_s)},
        "controllers": results,
        "plant_step_us_median": statistics.median(plant),
        "plant_step_us_p99": plant[int(0.99 * len(plant))],
        "machine": {"python": sys.version.split()[0], "platform": platform.platform(),
                    "processor": platform.processor()},
    }
    print(f"plant, one {1e3 / args.rate_hz:g} ms sample ({doc['settings']['substeps']} RK4 "
          f"sub-steps): median {doc['plant_step_us_median']:.1f} us, p99 "
          f"{doc['plant_step_us_p99']:.1f} us")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
