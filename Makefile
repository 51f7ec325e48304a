# Two commands on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
PIP_INSTALL := $(PY) -m pip install --quiet --disable-pip-version-check --no-input
LOCKS := requirements/runtime.lock requirements/dev.lock
# make wheelhouse: where, and for which IPC Python and platform (default: this machine's).
WHEELHOUSE ?= dist/wheelhouse
WHEELHOUSE_PYTHON_VERSION ?=
WHEELHOUSE_PLATFORM ?=

.PHONY: demo test test-quick check bench fuzz soak setup clean lock wheelhouse

setup: $(STAMP)

CHECK_PYTHON = $(PYTHON) -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null || { \
  echo "make: '$(PYTHON)' is missing or older than Python 3.11, which hil-gateway needs;" \
       "name another interpreter with PYTHON=, e.g. make setup PYTHON=python3.12" >&2; exit 1; }

# Re-install only when a lock or the project metadata changed (idempotent). The dev venv is
# requirements/dev.lock (runtime + test and check tools), every file checked against its hash;
# then the project, editable, in a separate call (a source tree has no hash). A venv that this
# rule created and could not finish is removed, and one without a working pip (what a failed
# creation leaves) is made again, so a failure never leaves a half venv behind.
$(STAMP): $(LOCKS) pyproject.toml
	@$(CHECK_PYTHON)
	@if ! $(PY) -m pip --version >/dev/null 2>&1; then \
	  rm -rf $(VENV); echo "$(PYTHON) -m venv $(VENV)"; \
	  $(PYTHON) -m venv $(VENV) && touch $(VENV)/.new || { rm -rf $(VENV); \
	    echo "make: '$(PYTHON) -m venv $(VENV)' failed (on Debian: apt-get install python3-venv); removed $(VENV)" >&2; \
	    exit 1; }; \
	fi
	$(PIP_INSTALL) --require-hashes -r requirements/dev.lock \
	  && $(PIP_INSTALL) --no-deps --no-build-isolation -e . \
	  || { if [ -f $(VENV)/.new ]; then rm -rf $(VENV); echo "make: install failed; removed the new $(VENV)" >&2; fi; \
	       exit 1; }
	@rm -f $(VENV)/.new
	touch $(STAMP)

# Re-generate the hashed locks from pyproject.toml (dependencies; extras test and check) and
# requirements/*.in with uv, pinned in requirements/lock-tool.txt and installed into a throwaway
# venv. uv keeps the versions already in a lock unless told otherwise (UV_LOCK_OPTS=--upgrade,
# or --upgrade-package NAME); dev.lock holds the shared packages at their runtime.lock versions.
# Resolved for CPython 3.11 on x86_64 Linux whatever machine runs it; the hashes cover every
# file of each pinned version (all platforms).
UV_COMPILE = --quiet --no-config --generate-hashes --python-version 3.11 \
  --python-platform x86_64-unknown-linux-gnu --custom-compile-command "make lock" $(UV_LOCK_OPTS)
# The line make lock adds below uv's header of each lock: what it is for.
RUNTIME_LOCK_NOTE := \# The venv on the IPC (deploy/install.sh, make wheelhouse): no test tools. pip --require-hashes
DEV_LOCK_NOTE := \# The dev venv (make setup): runtime.lock plus the test and check tools. pip --require-hashes
lock:
	@$(CHECK_PYTHON)
	@tool=$$(mktemp -d) && trap 'rm -rf "$$tool"' EXIT && set -e && export UV_CACHE_DIR="$$tool/cache" && \
	$(PYTHON) -m venv "$$tool" && \
	"$$tool/bin/pip" install --quiet --disable-pip-version-check --require-hashes -r requirements/lock-tool.txt && \
	"$$tool/bin/uv" pip compile $(UV_COMPILE) pyproject.toml requirements/runtime.in \
	  -o requirements/runtime.lock && \
	"$$tool/bin/uv" pip compile $(UV_COMPILE) pyproject.toml requirements/runtime.in requirements/dev.in \
	  --extra test --extra check -o requirements/dev.lock && \
	sed -i '2a\$(RUNTIME_LOCK_NOTE)' requirements/runtime.lock && \
	sed -i '2a\$(DEV_LOCK_NOTE)' requirements/dev.lock && \
	echo "make lock: wrote $(LOCKS)"

# Every wheel of requirements/runtime.lock (hash-checked) and a wheel of the project, plus a copy
# of the lock, in one directory to carry to an air-gapped IPC: there, deploy/install.sh
# --wheelhouse DIR installs with no network. For this machine's Python and platform unless
# WHEELHOUSE_PYTHON_VERSION (e.g. 3.12) and WHEELHOUSE_PLATFORM (platform tags, space-separated)
# say otherwise (see deploy/README.md).
wheelhouse: $(STAMP)
	sh deploy/install.sh --build-wheelhouse $(WHEELHOUSE) --python $(PY) \
	  $(if $(WHEELHOUSE_PYTHON_VERSION),--wheel-python-version $(WHEELHOUSE_PYTHON_VERSION)) \
	  $(foreach tag,$(WHEELHOUSE_PLATFORM),--wheel-platform $(tag))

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

# The default wheelhouse only: one named with WHEELHOUSE= may be elsewhere and is kept.
clean:
	rm -rf $(VENV) build *.egg-info dist/wheelhouse dist/wheelhouse.partial
