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


def test_timeseries_csv_reads_back_every_value_exactly(tmp_path: Path) -> None:
    """timeseries_<NAME>.csv: the header is the series' names, and every cell parses back to
    the same float64 as the result held (NaN where it held NaN): nothing rounded away."""
    import csv
    import math

    from hil.analysis.report import write_timeseries
    from hil.analysis.sim import simulate
    from hil.core.scenario import Scenario

    result = simulate("ofdesc", Scenario(duration_s=0.05))
    result.series["y_m"][3] = math.nan  # a missing value goes through as such
    (path,) = write_timeseries(tmp_path, [result])
    assert path.name == "timeseries_OFDESC.csv"
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == list(result.series)
    assert len(rows) == 1 + len(result.series["t_s"]) == 51
    for j, name in enumerate(rows[0]):
        want = [float(v) for v in result.series[name]]
        got = [float(row[j]) for row in rows[1:]]
        assert all(
            (math.isnan(a) and math.isnan(b)) or a == b for a, b in zip(got, want, strict=True)
        ), name
    assert rows[4][rows[0].index("y_m")] == "nan"
