"""fuzz/fuzz_rsi.py's own logic runs in CI without atheris (a fuzz-only dependency): a stand-in
module provides instrument_imports and FuzzedDataProvider, and the harness's test_one_input
runs on every seed of fuzz/corpus/rsi plus random raw and structured inputs. The real
time-boxed runs are `python -m fuzz.run` (tests/fuzz/test_fuzz_smoke.py when atheris is installed)."""

from __future__ import annotations

import contextlib
import importlib
import random
import sys
import types

import pytest

from tests.support.paths import REPO_ROOT

CORPUS = REPO_ROOT / "fuzz" / "corpus" / "rsi"


class _Provider:
    """The one FuzzedDataProvider call the harness makes, fed from the input bytes."""

    def __init__(self, data: bytes) -> None:
        self._data = data
        self._position = 0

    def ConsumeIntInRange(self, low: int, high: int) -> int:  # noqa: N802 - atheris' name
        byte = self._data[self._position] if self._position < len(self._data) else 0
        self._position += 1
        return low + byte % (high - low + 1)


@pytest.fixture()
def harness(monkeypatch: pytest.MonkeyPatch):
    stub = types.ModuleType("atheris")
    stub.instrument_imports = contextlib.nullcontext
    stub.FuzzedDataProvider = _Provider
    monkeypatch.setitem(sys.modules, "atheris", stub)
    monkeypatch.delitem(sys.modules, "fuzz.fuzz_rsi", raising=False)
    module = importlib.import_module("fuzz.fuzz_rsi")
    yield module
    sys.modules.pop("fuzz.fuzz_rsi", None)


def test_the_harness_holds_on_its_corpus_and_random_inputs(harness) -> None:
    seeds = [path.read_bytes() for path in sorted(CORPUS.iterdir())]
    assert any(seed[:1] == b"<" for seed in seeds) and any(seed[0] & 1 for seed in seeds)
    assert any(b"<CorrAct" in seed for seed in seeds) and any(b'D="2147483648"' in seed for seed in seeds)
    for seed in seeds:
        harness.test_one_input(seed)
    rng = random.Random(15)
    for _ in range(300):
        harness.test_one_input(bytes([1 | rng.randrange(256)]) + rng.randbytes(rng.randrange(1, 120)))
    for seed in seeds:
        if seed[:1] == b"<":
            for _ in range(20):  # single-byte mutations of the raw seeds
                i = rng.randrange(len(seed))
                harness.test_one_input(seed[:i] + bytes([rng.choice(b'<>/="-+019.eEA \x00')]) + seed[i + 1 :])


def test_the_harness_fails_on_an_out_of_bounds_frame(harness, monkeypatch: pytest.MonkeyPatch) -> None:
    """The invariant can fail: a parser that let a Delay past 2**31-1 through is reported."""
    from rsi import robot_frame as rsi

    monkeypatch.setattr(rsi, "RSI_LONG_MAX", 2**63)  # both parser paths now accept a larger Delay
    datagram = b'<Rob Type="KUKA"><Delay D="2147483648"/><IPOC>1</IPOC></Rob>'
    with pytest.raises(AssertionError, match="out-of-bounds"):
        harness.test_one_input(datagram)
