"""The CANopen network on real SocketCAN: the emulator's three devices and the master as two
processes on vcan0, lockstep, equal to hil sim --rig sync sample for sample (issue 13; the same
check as tests/canopen/test_controller_process.py on hil_local). Runs in the VM stage."""

from pathlib import Path

import pytest

from tests.canopen.test_controller_process import lockstep_across_processes_equals_sim

pytestmark = pytest.mark.socketcan


def test_canopen_lockstep_on_vcan0_equals_sim(tmp_path: Path) -> None:
    # a software-emulated VM is slow: a short run, generous timeouts (lockstep needs no speed)
    doc = lockstep_across_processes_equals_sim(
        tmp_path, ["--interface", "socketcan", "--channel", "vcan0"], duration_s=0.2, slow=5.0
    )
    assert doc["status"] == "done" and doc["samples"] == 200 and doc["missing_samples"] == 0
