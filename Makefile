# Two commands on a fresh machine: `make demo` and `make test`. Both set up what they need.
PY      ?= python3.11
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
HRSG    := $(BIN)/hrsg
DEMO    := recordings/demo/demo-leak-ramp6.csv
FOXJS   := tests/foxglove

.PHONY: all setup demo demo-live test lint typecheck unit soak reliability bench clean system-deps foxglove-client

all: test

$(BIN)/python:
	@command -v $(PY) >/dev/null 2>&1 || { echo "error: $(PY) not found (Python 3.11 is required)"; exit 2; }
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade "pip>=24"

# Re-install when the project metadata changes.
$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	@touch $(STAMP)

setup: $(STAMP)

# Headless Chromium renders HTML reports in the tests (Debian packages).
system-deps:
	@command -v chromium >/dev/null 2>&1 || { \
	  echo "installing chromium (Debian) for report rendering tests"; \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver >/dev/null) \
	  || echo "warning: chromium could not be installed; report screenshot tests will fail"; }

# The independent Foxglove client of the tests (npm @foxglove/ws-protocol, pinned by the
# committed package-lock.json); re-installed when the lock file changes.
$(FOXJS)/node_modules/.installed: $(FOXJS)/package-lock.json
	@command -v npm >/dev/null 2>&1 || { echo "error: npm not found (node 20 and npm are needed for tests/foxglove)"; exit 2; }
	cd $(FOXJS) && npm ci --no-audit --no-fund --silent
	@touch $@

foxglove-client: $(FOXJS)/node_modules/.installed

demo: setup
	@mkdir -p runs
	$(BIN)/python -m hrsg.demo

# Shadow mode beside a simulated DCS over OPC UA: dcs-sim at 10x, hrsg up for 2 min, the report.
demo-live: setup
	@mkdir -p runs
	$(BIN)/python -m hrsg.demo_live

lint: setup
	$(BIN)/ruff check pipeline services schemas hrsg tests benchmarks

typecheck: setup
	$(BIN)/mypy

unit: setup system-deps foxglove-client
	$(BIN)/python -m pytest -q -m "not slow" -p no:cacheprovider

test: lint typecheck unit

soak: setup system-deps foxglove-client
	$(BIN)/python -m pytest -q -m slow -p no:cacheprovider

# OPC UA faults under hrsg up (server killed/restarted, a 30 s blackhole; about 8 minutes).
reliability: setup
	$(BIN)/python -m pytest -q -m slow -p no:cacheprovider tests/opcua -s

# The whole table (under 10 minutes): prints it and writes docs/benchmarks.md and the
# README's figures. BENCH_ARGS adds options (e.g. --repo ../main-checkout for ratios).
# benchmarks/foxglove_bridge.py (not in the table) needs `make foxglove-client`.
bench: setup
	$(BIN)/python benchmarks/run_all.py --write $(BENCH_ARGS)

clean:
	rm -rf $(VENV) runs .mypy_cache .ruff_cache .pytest_cache .hypothesis $(FOXJS)/node_modules
