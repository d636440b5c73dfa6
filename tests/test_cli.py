"""Command-line behaviour that is not about results: progress output, help."""

from pathlib import Path

import pytest

from hil.cli import main
from hil.core.progress import ProgressBar


def test_progress_off_a_terminal_is_plain_lines(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Piped to a file, hil sim's progress is whole lines, never carriage-return frames."""
    rc = main(
        [
            "sim",
            "--controllers",
            "ofdc",
            "--duration-s",
            "0.5",
            "--no-plots",
            "--out",
            str(tmp_path),
        ]
    )
    assert rc == 0
    err = capsys.readouterr().err
    assert "\r" not in err
    lines = [ln for ln in err.splitlines() if "[1/1] OFDC" in ln]
    assert lines and lines[-1].rstrip().endswith("s")  # "done in ... s"
    assert any(ln.rstrip().endswith("%") for ln in lines)  # milestones as lines


def test_progress_on_a_terminal_redraws_in_place(capsys: pytest.CaptureFixture[str]) -> None:
    bar = ProgressBar("  [1/1] X", tty=True)
    for i in range(1, 11):
        bar.update(i / 10)
    bar.done("done")
    err = capsys.readouterr().err
    assert err.count("\r") == 11 and err.count("\n") == 1
