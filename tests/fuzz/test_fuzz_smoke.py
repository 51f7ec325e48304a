"""A short run of every atheris harness (fixed input count), so a harness that rots or a parser
that crashes on the seed corpus fails the suite. The time-boxed runs are `python -m fuzz.run`."""

import json
import subprocess
import sys

import pytest

from tests.support.paths import REPO_ROOT

pytest.importorskip("atheris", reason="atheris is a fuzz-only dependency (fuzz/requirements.txt), not installed")


@pytest.mark.slow
def test_every_harness_runs_its_corpus_and_mutations_without_a_crash(tmp_path):
    process = subprocess.run(
        [sys.executable, "-m", "fuzz.run", "--runs", "1500", "--out", str(tmp_path)],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert process.returncode == 0, process.stdout + process.stderr
    summary = {r["target"]: r for r in json.loads((tmp_path / "summary.json").read_text())}
    assert set(summary) == {"rsi", "e201", "slo"}
    for name, result in summary.items():
        assert result["execs"] == 1500 and not result["crash_files"], result
        assert any((REPO_ROOT / "fuzz" / "corpus" / name).iterdir())
        assert result["corpus"] > 0 and result["coverage"] > 0  # the seeds were loaded and instrumented
