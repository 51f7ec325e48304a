"""`hilgw demo` end to end (the cell demo): it runs, and what it prints adds up."""

import re
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow  # whole-stack run: make test-quick leaves it out


def test_cell_demo_runs_and_reports(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "cli", "demo", "--out", str(tmp_path)], capture_output=True, text=True, timeout=180
    )
    out = result.stdout
    assert "point  settle time" in out, out + result.stderr
    rows = [line for line in out.splitlines() if re.match(r"\s+\d+\s", line)]
    assert len(rows) == 4
    controller = re.search(r"controller: (\d+) cycles, late (\d+), faulty (\d+), stopped (\w+)", out)
    assert controller and int(controller.group(1)) > 300 and int(controller.group(3)) == 0
    trace_line = re.search(r"cycle trace: (\d+) records in (\d+) segment\(s\), dropped (\d+)", out)
    assert trace_line and int(trace_line.group(1)) > 300 and trace_line.group(3) == "0"
    assert list(tmp_path.glob("run-*/traces/*.csv"))
