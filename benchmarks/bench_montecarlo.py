"""Benchmark of ``hil montecarlo``: 1000 OFDESC variants of the paper's 10 s scenario, and the
speed-up from one to two local workers. Prints a table, writes JSON.

* headline: ``hil montecarlo --controllers ofdesc --variants 1000`` as a user runs it (a fresh
  process, embedded executor on all cores, figures included), wall time of the whole command
  against the 60 s target;
* scaling: the same study with one and with two workers, on a local Dask cluster
  (``--workers 1`` / ``--workers 2``) and on the embedded pool (``--processes 1`` / the
  headline's all-cores run), each a fresh process into a fresh directory. Two figures per run:
  the command's wall time (start-up included: interpreter, imports, cluster, kernel loading)
  and the steady-state throughput between the first and the last finished batch (from the part
  files' times), whose ratio is the speed-up without the fixed costs;
* the host: load averages, and from /proc/stat the CPU share of everything else (busy time of
  the host minus this benchmark's children) and the hypervisor's steal, per run; and the CPU
  seconds this command used per simulated run (independent of the others' load: it shows
  what an executor costs on top of the simulations).

Compare as ratios within one run (the machine is shared and noisy); with ``--repeats`` the
runs are interleaved (1 worker, 2 workers, ...) and medians are quoted::

    python benchmarks/bench_montecarlo.py --out out/bench_montecarlo.json
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from hil.rt.settings import machine_info

ROOT = Path(__file__).resolve().parent.parent
TARGET_S = 60.0
SPEEDUP_TARGET = 1.7


def _cpu_jiffies() -> tuple[int, int, int]:
    """(busy, total, steal) of all CPUs from /proc/stat, in clock ticks."""
    with open("/proc/stat") as fh:
        f = [int(v) for v in fh.readline().split()[1:]]
    user, nice, system, idle, iowait, irq, softirq, steal = (f + [0] * 8)[:8]
    busy = user + nice + system + irq + softirq
    return busy, busy + idle + iowait + steal, steal


def _children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def steady_runs_per_s(out: Path) -> float | None:
    """Runs per second between the first and the last finished batch (part file times)."""
    parts = sorted(
        (p.stat().st_mtime, pq.read_metadata(p).num_rows) for p in (out / "parts").glob("*.parquet")
    )
    if len(parts) < 3:
        return None
    span = parts[-1][0] - parts[0][0]
    return sum(n for _, n in parts[1:]) / span if span > 0 else None


def run_cli(args: list[str], out: Path) -> dict[str, Any]:
    """One ``hil montecarlo`` in a fresh process; its wall time and the host around it."""
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-m", "hil", "montecarlo", *args, "--out", str(out)]
    hz = os.sysconf("SC_CLK_TCK")
    ncpu = os.cpu_count() or 1
    load0 = os.getloadavg()
    busy0, total0, steal0 = _cpu_jiffies()
    cpu0 = _children_cpu_s()
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    busy1, total1, steal1 = _cpu_jiffies()
    ours = _children_cpu_s() - cpu0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    summary = json.loads((out / "summary.json").read_text())
    elapsed_cpu_s = max((total1 - total0) / hz, 1e-9)
    others = max(0.0, (busy1 - busy0) / hz - ours)
    return {
        "command": "hil montecarlo " + " ".join(args),
        "wall_s": wall,
        "study_wall_s": summary["wall_s"],
        "runs": summary["runs"]["simulated"],
        "failed_runs": summary["failed_runs"],
        "runs_per_s": summary["runs"]["simulated"] / wall,
        "steady_runs_per_s": steady_runs_per_s(out),
        "executor": summary["executor"],
        "cpu_s_this_command": ours,
        "host": {
            "load_avg_before": load0,
            "load_avg_after": os.getloadavg(),
            "others_cpu_share": others / elapsed_cpu_s,  # of all CPUs: 1.0 = every core busy
            "steal_share": (steal1 - steal0) / max(total1 - total0, 1),
            "cpus": ncpu,
        },
    }


def _median(xs: list[float | None]) -> float | None:
    v = [x for x in xs if x is not None]
    return statistics.median(v) if v else None


def _ratio(a: float | None, b: float | None) -> float | None:
    return a / b if a and b else None


def main() -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--out", default="out/bench_montecarlo.json", help="JSON output")
    p.add_argument("--variants", type=int, default=1000, help="variants of the headline run")
    p.add_argument(
        "--scaling-variants", type=int, default=1000, help="variants of the 1/2-worker runs"
    )
    p.add_argument(
        "--duration-s", type=float, default=10.0, help="scenario length (the paper's 10 s)"
    )
    p.add_argument("--repeats", type=int, default=1, help="interleaved repeats (medians quoted)")
    p.add_argument(
        "--skip-embedded-scaling", action="store_true", help="only the Dask 1/2-worker runs"
    )
    p.add_argument("--skip-headline", action="store_true", help="only the 1/2-worker runs")
    args = p.parse_args()

    warm = subprocess.run(
        [
            sys.executable,
            "-c",
            "from hil.analysis.sim import Scenario, simulate; simulate('ofdesc', Scenario(duration_s=0.01))",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    if warm.returncode != 0:
        raise SystemExit(f"warm-up failed:\n{warm.stderr[-3000:]}")
    common = ["--controllers", "ofdesc", "--duration-s", f"{args.duration_s:g}"]
    tmp = Path(tempfile.mkdtemp(prefix="bench_mc_"))
    started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    runs: dict[str, list[dict[str, Any]]] = {
        "headline": [],
        "dask1": [],
        "dask2": [],
        "embedded1": [],
        "embedded2": [],
    }
    try:
        for rep in range(args.repeats):
            print(f"repeat {rep + 1}/{args.repeats}", file=sys.stderr, flush=True)
            if not args.skip_headline:
                head = run_cli([*common, "--variants", str(args.variants)], tmp / "headline")
                runs["headline"].append(head)
                print(f"  headline {head['wall_s']:.1f} s", file=sys.stderr, flush=True)
            sv = ["--variants", str(args.scaling_variants), "--no-plots"]
            order = [("dask1", ["--workers", "1"]), ("dask2", ["--workers", "2"])]
            if not args.skip_embedded_scaling:
                order += [("embedded1", ["--processes", "1"]), ("embedded2", ["--processes", "2"])]
            for label, extra in order:
                r = run_cli([*common, *sv, *extra], tmp / label)
                runs[label].append(r)
                print(f"  {label} {r['wall_s']:.1f} s", file=sys.stderr, flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    def med(label: str, key: str) -> float | None:
        return _median([r[key] for r in runs[label]])

    scaling: dict[str, Any] = {}
    for kind in ("dask", "embedded"):
        one, two = runs[f"{kind}1"], runs[f"{kind}2"]
        if not one or not two:
            continue
        scaling[kind] = {
            "variants": args.scaling_variants,
            "wall_s": {"1": med(f"{kind}1", "wall_s"), "2": med(f"{kind}2", "wall_s")},
            "study_wall_s": {
                "1": med(f"{kind}1", "study_wall_s"),
                "2": med(f"{kind}2", "study_wall_s"),
            },
            "steady_runs_per_s": {
                "1": med(f"{kind}1", "steady_runs_per_s"),
                "2": med(f"{kind}2", "steady_runs_per_s"),
            },
            "speedup_wall": _median(
                [_ratio(a["wall_s"], b["wall_s"]) for a, b in zip(one, two, strict=True)]
            ),
            "speedup_steady": _median(
                [
                    _ratio(b["steady_runs_per_s"], a["steady_runs_per_s"])
                    for a, b in zip(one, two, strict=True)
                ]
            ),
            "target": SPEEDUP_TARGET,
        }
    head_wall = med("headline", "wall_s")
    result = {
        "benchmark": "hil montecarlo",
        "started": started,
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "machine": machine_info(),
        "settings": {
            "controller": "ofdesc",
            "duration_s": args.duration_s,
            "variants": args.variants,
            "scaling_variants": args.scaling_variants,
            "repeats": args.repeats,
            "study": "default: +-20 % uniform on bulk_modulus_pa, mass_kg, damping_nspm, leakage_m5_per_ns, valve_gain",
        },
        "headline": {
            "wall_s": head_wall,
            "target_s": TARGET_S,
            "within_target": bool(head_wall is not None and head_wall <= TARGET_S),
        },
        "scaling": scaling,
        "runs": runs,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")

    print(
        f"{'run':<12} {'wall s':>8} {'study s':>8} {'runs/s':>8} {'steady/s':>9} "
        f"{'CPU s/run':>9} {'others':>7} {'steal':>6}"
    )
    for label, rs in runs.items():
        for r in rs:
            st = r["steady_runs_per_s"]
            print(
                f"{label:<12} {r['wall_s']:>8.1f} {r['study_wall_s']:>8.1f} {r['runs_per_s']:>8.1f} "
                f"{'-' if st is None else f'{st:.1f}':>9} "
                f"{r['cpu_s_this_command'] / max(r['runs'], 1):>9.3f} "
                f"{100 * r['host']['others_cpu_share']:>6.0f}% "
                f"{100 * r['host']['steal_share']:>5.0f}%"
            )
    if head_wall is not None:
        print(
            f"headline: {args.variants} OFDESC variants in {head_wall:.1f} s (target {TARGET_S:g} s)"
        )
    for kind, s in scaling.items():
        wall, steady = s["speedup_wall"], s["speedup_steady"]
        print(
            f"{kind}: 1 -> 2 workers speed-up {'-' if wall is None else f'{wall:.2f}'}x wall, "
            f"{'-' if steady is None else f'{steady:.2f}'}x steady state (target {SPEEDUP_TARGET}x)"
        )
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
