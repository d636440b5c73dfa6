"""Many offline simulations, in this process or on a process pool, with progress on stderr."""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

from controller.controllers import ControllerConfig
from hil.analysis.sim import simulate
from hil.core.progress import ProgressBar
from hil.core.records import SimResult
from hil.core.scenario import Scenario

_log = logging.getLogger(__name__)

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
                _log.info(
                    f"  [{done}/{total}] {label(jobs[i]):<28} done "
                    f"(elapsed {time.perf_counter() - t0:6.1f} s)"
                )
    return [r for r in results if r is not None]
