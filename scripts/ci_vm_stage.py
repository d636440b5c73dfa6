#!/usr/bin/env python3
"""CI stage after the host suite: the SocketCAN checks on a real vcan0, in a qemu VM (issue 6).

The host kernel has no SocketCAN, so this boots the VM of ``scripts/vcan_vm.py`` once and runs
``scripts/ci_vm_guest.sh`` there; the VM shares the repository read-write and everything it
writes goes to ``out/vm-stage/`` (gitignored, cleared at the start). The checks:

1. ``pytest -m socketcan tests/socketcan`` with the project's venv, in the VM: at least one test
   must have run (not skipped) and none may fail (counted from the JUnit report).
2. A short lockstep ``hil run`` over socketcan vcan0 in the VM against the same run over
   udp_multicast on the host, done before the boot: the summaries must agree (rel 1e-9) on
   max |e|, RMS e and every energy term.
3. ``candump -L vcan0`` captured during (2), decoded on the host with cantools' own decoder
   (``python -m cantools decode``, not the project's codec): one SensorPosition and one
   ValveCommand per sample (sample counters 0..N-1), nothing undecodable besides the two marker
   frames, the same frames per ID as the emulator's own record.
4. Malformed frames from ``cansend`` rejected and counted by the project's nodes, kernel
   receive filters and error frames (tests in tests/socketcan, so part of (1) too).

Usage: ``python3 scripts/ci_vm_stage.py [--vm-timeout S]`` from anywhere (needs ``.venv``:
``make test`` makes it; root the first time, to apt-get the VM's packages). ``.ci/run`` runs it
after ``make test``. Exit status 0 when all four checks pass, 1 otherwise; the VM's own failures
are reported with their reason (timeout, no qemu, no kernel). Python 3.11 standard library only.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import re
import shutil
import subprocess
import sys
import threading
import time
import xml.etree.ElementTree as ET
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
VM = REPO / "scripts" / "vcan_vm.py"
PYTHON = REPO / ".venv" / "bin" / "python"
OUT_REL = Path("out/vm-stage")
OUT = REPO / OUT_REL
DBC = REPO / "dbc" / "hil_ehs.dbc"

VM_TIMEOUT_S = 1500  # boot + everything in the VM; 2.3-2.8 min on 2 cores before the CANopen
# and conformance runs were added; the whole conformance suite did not fit in 900 s
HOST_RUN_TIMEOUT_S = 600
CONTROLLER = "OFDESC"
DURATION_S, RATE_HZ = 0.5, 1000  # as in ci_vm_guest.sh (hil run's default rate)
SAMPLES = round(DURATION_S * RATE_HZ)
REL_TOL = 1e-9
MARKERS = {"7FF#5354415254": "START", "7FF#454E44": "END"}  # see ci_vm_guest.sh
#: the tests that make up check (4), by test id
CHECK4_TESTS = (
    "test_malformed.test_plant_rejects_malformed_commands_from_cansend",
    "test_malformed.test_controller_rejects_malformed_positions_from_cansend",
    "test_vcan.test_kernel_receive_filters_drop_other_ids",
    "test_vcan.test_error_frames_are_counted_not_fatal",
)
EXIT_TIMEOUT, EXIT_SETUP = 124, 125  # vcan_vm.py's


def say(message: str) -> None:
    """Print a line of the stage's own."""
    print(f"[vm-stage] {message}", flush=True)


@dataclass
class Verdict:
    """One check's outcome and a one-line explanation."""

    name: str
    ok: bool
    detail: str

    def line(self) -> str:
        return f"{'PASS' if self.ok else 'FAIL'}  {self.name}: {self.detail}"


# --------------------------------------------------------------------------- running things


def run_logged(
    argv: list[str], log: Path, timeout_s: float, env: dict[str, str] | None = None
) -> tuple[int, list[str], float]:
    """Run argv, echo its output (stdout+stderr) line by line and keep it in ``log``.

    Returns (exit status, lines, seconds). A watchdog kills it after ``timeout_s``
    (exit status 124 then), so the stage can never hang.
    """
    started = time.monotonic()
    lines: list[str] = []
    proc = subprocess.Popen(
        argv,
        cwd=REPO,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        errors="replace",
        env=None if env is None else {**os.environ, **env},
    )
    fired = threading.Event()

    def kill() -> None:
        fired.set()
        proc.terminate()  # vcan_vm.py kills its qemu on SIGTERM
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()

    watchdog = threading.Timer(timeout_s, kill)
    watchdog.start()
    try:
        assert proc.stdout is not None
        with open(log, "w") as keep:
            for line in proc.stdout:
                sys.stdout.write(line)
                sys.stdout.flush()
                keep.write(line)
                lines.append(line.rstrip("\n"))
        rc = proc.wait()
    finally:
        watchdog.cancel()
    if fired.is_set():
        say(f"TIMEOUT: {argv[0]} ... did not finish within {timeout_s:g} s and was killed")
        rc = EXIT_TIMEOUT
    return rc, lines, time.monotonic() - started


def read_rc(name: str) -> int | None:
    """An exit status the guest script wrote to OUT/name, or None."""
    try:
        return int((OUT / name).read_text().strip())
    except (OSError, ValueError):
        return None


def load_json(path: Path) -> dict[str, Any] | None:
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


# --------------------------------------------------------------------------- (1) and (4): JUnit


@dataclass
class Junit:
    """The VM's pytest run as read from its JUnit XML."""

    outcomes: dict[str, str]  # "module.test" -> passed / failed / skipped
    properties: dict[str, str]
    skip_reasons: list[str]


def read_junit(path: Path) -> Junit | None:
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError):
        return None
    outcomes: dict[str, str] = {}
    properties: dict[str, str] = {}
    reasons: list[str] = []
    for prop in root.iter("property"):
        properties[prop.get("name", "")] = prop.get("value", "")
    for case in root.iter("testcase"):
        test_id = f"{case.get('classname', '').rsplit('.', 1)[-1]}.{case.get('name')}"
        if case.find("failure") is not None or case.find("error") is not None:
            outcomes[test_id] = "failed"
        elif (skipped := case.find("skipped")) is not None:
            outcomes[test_id] = "skipped"
            reasons.append(f"{test_id}: {skipped.get('message', '')}")
        else:
            outcomes[test_id] = "passed"
    return Junit(outcomes, properties, reasons)


def check_tests(junit: Junit | None) -> Verdict:
    name = "(1) pytest -m socketcan tests/socketcan in the VM"
    pytest_rc = read_rc("pytest.rc")
    if junit is None:
        return Verdict(name, False, f"no JUnit report (pytest exit {pytest_rc}): did it run?")
    counts = Counter(junit.outcomes.values())
    ran = counts["passed"] + counts["failed"]
    detail = (
        f"{ran} ran, {counts['passed']} passed, {counts['failed']} failed, "
        f"{counts['skipped']} skipped (pytest exit {pytest_rc})"
    )
    for reason in junit.skip_reasons:
        say(f"skipped in the VM: {reason}")
    ok = ran > 0 and counts["failed"] == 0 and pytest_rc == 0
    if ran == 0:
        detail += ": nothing ran, is vcan0 up in the VM?"
    return Verdict(name, ok, detail)


def check_malformed(junit: Junit | None) -> Verdict:
    name = "(4) malformed frames from cansend, kernel filters, error frames"
    if junit is None:
        return Verdict(name, False, "no JUnit report")
    results = {t: junit.outcomes.get(t, "missing") for t in CHECK4_TESTS}
    bad = {t: r for t, r in results.items() if r != "passed"}
    counters = "; ".join(f"{k} {v}" for k, v in sorted(junit.properties.items()))
    if bad:
        return Verdict(name, False, f"not passed: {bad}; counters: {counters or '-'}")
    return Verdict(name, True, f"{len(results)} tests passed; counters: {counters}")


# --------------------------------------------------------------------------- (2) lockstep


def compared_values(summary: dict[str, Any]) -> dict[str, float]:
    c = summary["controllers"][CONTROLLER]
    values = {"max_abs_error_mm": c["max_abs_error_mm"], "rms_error_mm": c["rms_error_mm"]}
    values.update({f"energy_kj.{k}": v for k, v in c["energy_kj"].items()})
    return {k: float(v) for k, v in values.items()}


def rel_diff(x: float, y: float) -> float:
    """Relative difference; 0 for equal values (and two NaNs), NaN if only one is NaN."""
    if x == y or (math.isnan(x) and math.isnan(y)):
        return 0.0
    return abs(x - y) / max(abs(x), abs(y))


def compare_series(a: Path, b: Path) -> str:
    """Column by column comparison of two time series CSVs (information, not a criterion)."""
    try:
        with open(a) as fa, open(b) as fb:
            rows_a, rows_b = list(csv.reader(fa)), list(csv.reader(fb))
    except OSError as exc:
        return f"not compared ({exc})"
    if not rows_a or not rows_b or rows_a[0] != rows_b[0] or len(rows_a) != len(rows_b):
        return "different columns or lengths"
    header = rows_a[0]
    worst = dict.fromkeys(header, 0.0)
    for ra, rb in zip(rows_a[1:], rows_b[1:], strict=True):
        for col, x, y in zip(header, ra, rb, strict=True):
            if x != y:
                try:
                    diff = rel_diff(float(x), float(y))
                except ValueError:  # not numbers
                    diff = math.inf
                worst[col] = max(worst[col], math.inf if math.isnan(diff) else diff)
    differ = sorted((c for c in header if worst[c]), key=lambda c: -worst[c])
    if not differ:
        return f"all {len(header)} columns bit-identical"
    more = f" and {len(differ) - 3} more" if len(differ) > 3 else ""
    largest = ", ".join(f"{c} {worst[c]:.2g}" for c in differ[:3])
    return f"{len(header) - len(differ)}/{len(header)} columns identical; rel. diff {largest}{more}"


def check_lockstep(host_rc: int) -> Verdict:
    name = "(2) lockstep hil run: socketcan vcan0 (VM) vs udp_multicast (host)"
    vm_rc = read_rc("hil-run.rc")
    host = load_json(OUT / "host-run" / "summary.json")
    vm = load_json(OUT / "vm-run" / "summary.json")
    if host_rc != 0 or host is None:
        return Verdict(name, False, f"the host run failed (exit {host_rc})")
    if vm_rc != 0 or vm is None:
        return Verdict(name, False, f"the VM run failed (exit {vm_rc}); see its output above")
    interfaces = (host["settings"].get("interface"), vm["settings"].get("interface"))
    if interfaces != ("udp_multicast", "socketcan"):
        return Verdict(name, False, f"unexpected interfaces (host, VM) = {interfaces}")
    a, b = compared_values(host), compared_values(vm)
    if a.keys() != b.keys():
        return Verdict(name, False, f"different keys: {sorted(a.keys() ^ b.keys())}")
    rel = {key: rel_diff(a[key], b[key]) for key in a}
    worst_key = max(rel, key=lambda k: math.inf if math.isnan(rel[k]) else rel[k])
    worst = rel[worst_key]
    identical = sum(r == 0.0 for r in rel.values())
    csv_name = f"timeseries_{CONTROLLER}.csv"
    detail = (
        f"{identical}/{len(a)} values identical, largest relative difference {worst:.3g}"
        f"{f' ({worst_key})' if worst else ''}; max|e| {b['max_abs_error_mm']:.6g} mm, "
        f"RMS {b['rms_error_mm']:.6g} mm, supply {b['energy_kj.supply']:.6g} kJ; {csv_name}: "
        + compare_series(OUT / "host-run" / csv_name, OUT / "vm-run" / csv_name)
    )
    return Verdict(name, worst <= REL_TOL, detail)


# --------------------------------------------------------------------------- (3) candump


LINE = re.compile(r"^\([\d.]+\)\s+\S+\s+(?P<frame>[0-9A-Fa-f]+#\S*)\s+::\s+(?P<rest>.*)$")


def check_capture() -> Verdict:
    name = "(3) candump -L vcan0 of the VM run, decoded by cantools"
    capture = OUT / "candump.log"
    if read_rc("candump.rc") != 0 or not capture.exists():
        return Verdict(name, False, f"no complete capture (candump.rc {read_rc('candump.rc')})")
    with open(capture, "rb") as stdin:
        done = subprocess.run(
            [str(PYTHON), "-m", "cantools", "decode", "--single-line", str(DBC)],
            stdin=stdin,
            capture_output=True,
            text=True,
            check=False,
            timeout=300,
        )
    if done.returncode != 0:
        return Verdict(
            name, False, f"cantools decode exited {done.returncode}: {done.stderr.strip()[-300:]}"
        )
    (OUT / "candump.decoded.txt").write_text(done.stdout)
    names: Counter[str] = Counter()
    samples: dict[str, list[int]] = {"SensorPosition": [], "ValveCommand": []}
    by_id: Counter[str] = Counter()
    markers: list[str] = []
    order = ""  # one letter a line: S(TART), E(ND) marker, F(rame) of the run
    problems: list[str] = []
    lines = done.stdout.splitlines()
    for line in lines:
        m = LINE.match(line)
        if m is None:
            problems.append(line)
            continue
        frame, rest = m["frame"].upper(), m["rest"]
        if frame in MARKERS:
            markers.append(MARKERS[frame])
            order += MARKERS[frame][0]
            continue
        order += "F"
        decoded = re.match(r"(\w+)\((.*)\)$", rest)
        if decoded is None:  # e.g. "Unknown frame id ...", "Wrong data size ..."
            problems.append(line)
            continue
        names[decoded[1]] += 1
        by_id[f"0x{int(frame.split('#')[0], 16):X}"] += 1
        if decoded[1] in samples:
            found = re.search(r"SampleCounter: (\d+)", decoded[2])
            samples[decoded[1]].append(int(found[1]) if found else -1)
    vm = load_json(OUT / "vm-run" / "summary.json") or {}
    ctrl = vm.get("controllers", {}).get(CONTROLLER, {})
    retrans = ctrl.get("counters", {}).get("plant", {}).get("sensor_retransmissions", 0)
    expected = SAMPLES + retrans
    plant_view = vm.get("bus", {}).get("frames_by_id", {})
    errors = []
    if not re.fullmatch(r"S+F*E", order):
        errors.append("the capture is not START marker(s), the run, then the END marker")
    if problems:
        errors.append(f"{len(problems)} lines not decoded, first: {problems[0]!r}")
    for msg, got in samples.items():
        if len(got) != expected or set(got) != set(range(SAMPLES)):
            errors.append(
                f"{msg}: {len(got)} frames (expected {expected}), "
                f"{len(set(got))} distinct sample counters (expected 0..{SAMPLES - 1})"
            )
    if dict(by_id) != plant_view:
        errors.append(f"per ID {dict(by_id)} != the emulator's record {plant_view}")
    counts = ", ".join(f"{n} {c}" for n, c in sorted(names.items()))
    detail = (
        f"{len(lines)} frames: {counts}, markers {len(markers)}"
        f"{f', {retrans} sensor retransmissions' if retrans else ''}"
    )
    if errors:
        return Verdict(name, False, detail + "; " + "; ".join(errors))
    return Verdict(
        name,
        True,
        detail + f"; sample counters 0..{SAMPLES - 1} complete, "
        "per-ID counts equal the emulator's record",
    )


# --------------------------------------------------------------------------- the stage


def hil_run_argv(out: Path, interface: list[str]) -> list[str]:
    return [
        str(PYTHON),
        "-m",
        "hil",
        "run",
        "--mode",
        "lockstep",
        *interface,
        "--controllers",
        CONTROLLER.lower(),
        "--duration-s",
        f"{DURATION_S:g}",
        "--out",
        str(out),
        "--no-plots",
    ]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--vm-timeout",
        type=float,
        default=VM_TIMEOUT_S,
        help=f"hard limit for the VM, boot included, in seconds (default {VM_TIMEOUT_S})",
    )
    vm_timeout = parser.parse_args().vm_timeout
    started = time.monotonic()
    if not PYTHON.exists():
        say(f"ERROR: {PYTHON} does not exist: run `make test` (or `make .venv/.installed`) first")
        return 1
    shutil.rmtree(OUT, ignore_errors=True)
    OUT.mkdir(parents=True)

    say("preparing the VM (packages, kernel, initramfs; cached outside the repository)")
    rc, _, prep_s = run_logged([sys.executable, str(VM), "prepare"], OUT / "prepare.log", 1800)
    if rc != 0:
        say(
            f"ERROR: the VM could not be prepared (exit {rc}; reason above, log in "
            f"{OUT_REL}/prepare.log): check that qemu-system-x86 and the kernel package "
            "can be installed from the Debian archive"
        )
        return 1

    say(f"host: lockstep hil run over udp_multicast ({DURATION_S:g} s at {RATE_HZ} Hz)")
    host_rc, _, host_s = run_logged(
        hil_run_argv(OUT / "host-run", ["--interface", "udp_multicast"]),
        OUT / "host-run.log",
        HOST_RUN_TIMEOUT_S,
    )

    # numba: compile every kernel here, for a generic x86-64 CPU, into the cache the guest sees
    # (the host's files are the guest's); compiling them under software emulation would take
    # longer than the whole stage. The guest exports the same NUMBA_CPU_NAME.
    say("host: compiling the kernels for a generic CPU (numba cache shared with the VM)")
    rc, _, _ = run_logged(
        [str(PYTHON), "-m", "hil.cli.warmup"],
        OUT / "warmup.log",
        600,
        {"NUMBA_CPU_NAME": "generic"},
    )
    if rc != 0:
        say(f"ERROR: compiling the kernels failed (exit {rc}; log in {OUT_REL}/warmup.log)")
        return 1

    say(f"VM: one boot for everything (timeout {vm_timeout:g} s)")
    # relative path: the guest's cwd is the repository, whatever its absolute path
    guest = f"sh scripts/ci_vm_guest.sh {OUT_REL}"
    vm_argv = [sys.executable, str(VM), "run", "--timeout", f"{vm_timeout:g}"]
    vm_argv += ["--cwd", str(REPO), "--", guest]
    vm_rc, vm_lines, vm_s = run_logged(vm_argv, OUT / "vm.log", vm_timeout + 120)
    if vm_rc == EXIT_TIMEOUT:
        say(
            f"ERROR: the VM did not finish within {vm_timeout:g} s and was killed; "
            "the checks below see only what it wrote before"
        )
    elif vm_rc == EXIT_SETUP:
        say("ERROR: the VM could not be booted (reason above)")
    elif vm_rc != 0:
        say(f"ERROR: the script in the VM exited {vm_rc}")

    junit = read_junit(OUT / "junit.xml")
    verdicts = [
        check_tests(junit),
        check_lockstep(host_rc),
        check_capture(),
        check_malformed(junit),
    ]

    up = next(
        (m[1] for line in vm_lines if (m := re.search(r"up ([\d.]+) s at the first", line))), "?"
    )
    ran = sum(r in ("passed", "failed") for r in junit.outcomes.values()) if junit else 0
    passed = sum(r == "passed" for r in junit.outcomes.values()) if junit else 0
    say("=" * 78)
    say(f"tests run inside the VM: {ran}, passed: {passed}")
    for verdict in verdicts:
        say(verdict.line())
    say(
        f"times: prepare {prep_s:.1f} s, host run {host_s:.1f} s, VM {vm_s:.1f} s (guest kernel "
        f"up after {up} s), stage {time.monotonic() - started:.1f} s; outputs in {OUT_REL}/"
    )
    ok = vm_rc == 0 and all(v.ok for v in verdicts)
    say("VM stage: " + ("PASS" if ok else "FAIL"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
