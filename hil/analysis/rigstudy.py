"""``hil sweep --rig-cases`` and the delay and spool-bandwidth axes of ``hil sweep``: how the
paper's design and the rig-aware variants (docs/rig-compensation.md) hold up when the rig is not
ideal, side by side.

* the cases: the table of the rig-dynamics issue (both commands late by 1, 2, 3 samples; u1 or
  u2 alone; a PRV lag; a spool at 150 and 80 Hz; everything together), every controller, the
  paper's design and the compensated one;
* the margins: max |e| along a delay axis (samples, both commands) and a spool-bandwidth axis,
  and the first value at which it passes 0.1 mm (the delay) or the bandwidth below which it does
  (linear interpolation between grid points), for each controller and design.

Pure computation over :func:`hil.analysis.sim.simulate`; the CLI is in :mod:`hil.cli`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from controller import ControllerConfig
from hil.analysis.batch import Job, run_many
from hil.analysis.report import build_summary, controller_metrics
from hil.core.scenario import Scenario
from plant_emulator.params import RigParams

LIMIT_MM = 0.1


@dataclass(frozen=True)
class RigCase:
    """One row of the study: the rig's transport and sensor, and the valve dynamics."""

    label: str
    rig: RigParams = field(default_factory=RigParams)
    spool_bandwidth_hz: float = 0.0
    spool_damping: float = 0.7
    prv_time_constant_s: float = 0.0

    def apply(
        self, scenario: Scenario, config: ControllerConfig, compensation: bool
    ) -> tuple[Scenario, ControllerConfig]:
        """The scenario's plant and the controller's knowledge, both with this case's rig."""
        valves = {
            "spool_bandwidth_hz": self.spool_bandwidth_hz,
            "spool_damping": self.spool_damping,
            "prv_time_constant_s": self.prv_time_constant_s,
        }
        plant = dataclasses.replace(scenario.plant, **valves)  # type: ignore[arg-type]
        model = dataclasses.replace(config.model, **valves)  # type: ignore[arg-type]
        sc = dataclasses.replace(scenario, plant=plant, rig=self.rig)
        cfg = dataclasses.replace(config, model=model, rig=self.rig, compensation=compensation)
        return sc, cfg


def _both(n: int) -> RigParams:
    return RigParams(u1_delay_samples=n, u2_delay_samples=n)


#: The rig-dynamics issue's table, row by row (its spool rows used a crude filter in a hook;
#: here the spool is a state of the plant).
CASES = (
    RigCase("nothing (the paper's rig)"),
    RigCase("u1 and u2 both 1 sample late", _both(1)),
    RigCase("u1 alone 1 sample late", RigParams(u1_delay_samples=1)),
    RigCase("u2 alone 1 sample late", RigParams(u2_delay_samples=1)),
    RigCase("both 2 samples late", _both(2)),
    RigCase("both 3 samples late", _both(3)),
    RigCase("both 1 late, PRV lag 5 ms", _both(1), prv_time_constant_s=0.005),
    RigCase("both 1 late, PRV lag 10 ms", _both(1), prv_time_constant_s=0.01),
    RigCase("PDV spool 150 Hz, zeta 0.7", spool_bandwidth_hz=150.0),
    RigCase("PDV spool 80 Hz, zeta 0.7", spool_bandwidth_hz=80.0),
    RigCase(
        "both 1 late, spool 80 Hz, PRV lag 10 ms",
        _both(1),
        spool_bandwidth_hz=80.0,
        prv_time_constant_s=0.01,
    ),
)


def _run(
    cases: Sequence[RigCase],
    names: Sequence[str],
    scenario: Scenario,
    config: ControllerConfig,
    workers: int,
) -> dict[tuple[str, bool], dict[str, Any]]:
    """{(case label, compensated?): build_summary of its controllers}."""
    jobs: list[Job] = []
    keys = []
    for case in cases:
        for comp in (False, True):
            sc, cfg = case.apply(scenario, config, comp)
            for n in names:
                jobs.append((n, sc, cfg, {}))
                keys.append((case.label, comp))
    results = run_many(jobs, workers, label=lambda j: f"{j[0].upper()} {j[1].rig}")
    grouped: dict[tuple[str, bool], list[Any]] = {}
    for key, r in zip(keys, results, strict=True):
        grouped.setdefault(key, []).append(r)
    return {key: build_summary(rs, {}) for key, rs in grouped.items()}


def rig_cases(
    names: Sequence[str], scenario: Scenario, config: ControllerConfig, workers: int = 1
) -> dict[str, Any]:
    """The cases table: max |e| and the OFDESC saving, paper's design and compensated."""
    summaries = _run(CASES, names, scenario, config, workers)
    rows = []
    for case in CASES:
        row: dict[str, Any] = {"case": case.label, "rig": dataclasses.asdict(case.rig)}
        for comp in (False, True):
            s = summaries[(case.label, comp)]
            design = "compensated" if comp else "paper"
            row[design] = {
                name: {
                    "max_abs_error_mm": c["max_abs_error_mm"],
                    "supply_kj": c["energy_kj"]["supply"],
                }
                for name, c in s["controllers"].items()
            }
            saving = s.get("comparison", {}).get("ofdesc_saving_vs_ofdc_pct", {})
            row[design]["ofdesc_saving_pct"] = saving.get("supply_paper_style")
        rows.append(row)
    return {"settings": _settings(scenario), "cases": rows}


def _crossing(values: Sequence[float], errors: Sequence[float], rising: bool) -> float | None:
    """The axis value where the error passes LIMIT_MM (linear interpolation), or None."""
    for i in range(1, len(values)):
        a, b = errors[i - 1], errors[i]
        if a <= LIMIT_MM < b:
            frac = (LIMIT_MM - a) / (b - a)
            return values[i - 1] + frac * (values[i] - values[i - 1])
    if errors and errors[0] > LIMIT_MM:
        return values[0]
    return None


def margins(
    names: Sequence[str],
    scenario: Scenario,
    config: ControllerConfig,
    delays_samples: Sequence[int],
    spool_bandwidths_hz: Sequence[float],
    workers: int = 1,
) -> dict[str, Any]:
    """max |e| along the delay and the spool-bandwidth axes, and where each passes 0.1 mm."""
    delay_cases = [RigCase(f"delay {d}", _both(d)) for d in delays_samples]
    # from the fastest spool down: the error grows as the bandwidth falls
    bands = sorted(spool_bandwidths_hz, reverse=True)
    spool_cases = [RigCase(f"spool {b:g} Hz", spool_bandwidth_hz=b) for b in bands]
    summaries = _run([*delay_cases, *spool_cases], names, scenario, config, workers)
    out: dict[str, Any] = {
        "settings": _settings(scenario),
        "delays_samples": list(delays_samples),
        "spool_bandwidths_hz": bands,
        "limit_mm": LIMIT_MM,
        "controllers": {},
    }
    for name in (n.upper() for n in names):
        entry: dict[str, Any] = {}
        for comp in (False, True):
            design = "compensated" if comp else "paper"
            de = [
                summaries[(c.label, comp)]["controllers"][name]["max_abs_error_mm"]
                for c in delay_cases
            ]
            se = [
                summaries[(c.label, comp)]["controllers"][name]["max_abs_error_mm"]
                for c in spool_cases
            ]
            entry[design] = {
                "delay_max_abs_error_mm": de,
                "spool_max_abs_error_mm": se,
                # delay (samples) at which max |e| passes 0.1 mm; None: not within the axis
                "delay_limit_samples": _crossing([float(d) for d in delays_samples], de, True),
                # bandwidth (Hz) below which max |e| passes 0.1 mm (the axis runs downwards)
                "spool_limit_hz": _crossing(bands, se, False),
                # already beyond 0.1 mm at the axis' most benign value
                "above_everywhere": bool(de and de[0] > LIMIT_MM),
            }
        out["controllers"][name] = entry
    return out


def _settings(scenario: Scenario) -> dict[str, Any]:
    return {
        "plant": scenario.plant_model,
        "rate_hz": scenario.rate_hz,
        "duration_s": scenario.duration_s,
        "metric_window_s": list(scenario.metric_window_s),
        "trajectory": repr(scenario.trajectory),
    }


def format_cases(study: dict[str, Any]) -> str:
    names = [n for n in study["cases"][0]["paper"] if n != "ofdesc_saving_pct"]
    head = f"{'case':<42}" + "".join(f"{n:>17}" for n in names) + f"{'saving %':>17}"
    lines = [
        "max |e| over the metric window, mm: the paper's design / the compensated one",
        head,
        "-" * len(head),
    ]
    for row in study["cases"]:
        cells = []
        for n in names:
            a = row["paper"][n]["max_abs_error_mm"]
            b = row["compensated"][n]["max_abs_error_mm"]
            cells.append(f"{a:.4f}/{b:.4f}")
        sa, sb = row["paper"]["ofdesc_saving_pct"], row["compensated"]["ofdesc_saving_pct"]
        sav = "-" if sa is None else f"{sa:.1f}/{sb:.1f}"
        lines.append(f"{row['case']:<42}" + "".join(f"{c:>17}" for c in cells) + f"{sav:>17}")
    lines.append(
        "(saving: OFDESC's paper-style supply energy against OFDC's in the same case, paper/"
        "compensated; PID and SMC have no compensated variant: both columns are the paper's)"
    )
    return "\n".join(lines)


def format_margins(m: dict[str, Any]) -> str:
    lines = [
        f"where max |e| passes {m['limit_mm']} mm: delay of both commands (samples) and spool "
        "bandwidth (Hz, below which), the paper's design / the compensated one",
        f"{'controller':<12}{'delay':>22}{'spool':>22}",
    ]

    def f(v: float | None, unit: str) -> str:
        return "beyond the axis" if v is None else f"{v:.2f} {unit}"

    for name, e in m["controllers"].items():
        p, c = e["paper"], e["compensated"]
        if p["above_everywhere"] and c["above_everywhere"]:
            lines.append(f"{name:<12}{'above 0.1 mm everywhere, the ideal rig included':>44}")
            continue
        lines.append(
            f"{name:<12}{f(p['delay_limit_samples'], 'smp') + ' / ' + f(c['delay_limit_samples'], 'smp'):>44}"
            f"{f(p['spool_limit_hz'], 'Hz') + ' / ' + f(c['spool_limit_hz'], 'Hz'):>40}"
        )
    lines.append(
        f"delay axis {m['delays_samples']} samples; spool axis {m['spool_bandwidths_hz']} Hz"
    )
    return "\n".join(lines)


__all__ = [
    "CASES",
    "LIMIT_MM",
    "RigCase",
    "controller_metrics",
    "format_cases",
    "format_margins",
    "margins",
    "rig_cases",
]
