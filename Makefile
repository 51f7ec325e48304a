# Two commands on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test test-quick check bench fuzz soak setup clean

setup: $(STAMP)

# Re-install only when the lock or the project metadata changed (idempotent).
$(STAMP): requirements.lock pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements.lock
	$(PY) -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
	touch $(STAMP)

# The main job: the paper's experiment on the digital twin through the real stack (97-117 s
# per seed on 2 cores; `hilgw demo` is the one-minute look at the closed loop).
demo: $(STAMP)
	$(VENV)/bin/hilgw sim experiment --out out/experiment

# The gates every change passes (make test runs them first): ruff lint and format, the import
# contracts of the layers ([tool.importlinter] in pyproject.toml, docs/architecture.md), and
# mypy (--strict on rsi/, --check-untyped-defs on drivers/ and control/).
check: $(STAMP)
	$(VENV)/bin/ruff check --no-cache .
	$(VENV)/bin/ruff format --check --no-cache .
	PYTHONPATH=. $(VENV)/bin/lint-imports --no-cache
	$(VENV)/bin/mypy --strict rsi
	$(VENV)/bin/mypy --check-untyped-defs drivers control

test: check
	$(PY) -m pytest -q

# For local work: the tests not marked slow (whole-stack runs, process start-ups, long
# property and concurrency runs), in under a minute on 2 cores. `make test` runs them all.
test-quick: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

bench: $(STAMP)
	$(PY) -m bench.run_all

# Coverage-guided fuzzing (atheris, a fuzz-only dependency), about 60 s per target.
fuzz: $(STAMP)
	$(PY) -m pip install --quiet --disable-pip-version-check -r fuzz/requirements.txt
	$(PY) -m fuzz.run --seconds 60

# One hour at 4 ms on the emulated cell: late replies, memory, trace size.
soak: $(STAMP)
	$(PY) -m bench.soak --minutes 60

clean:
	rm -rf $(VENV) build *.egg-info
