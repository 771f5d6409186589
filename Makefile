# Two commands for a new user: `make demo` (the whole pipeline) and `make test` (the test suite).
# Each creates the virtual environment and installs the project when needed.

PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.spbtrack-installed

.PHONY: demo test lint browser broker clean-venv

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/spbtrack demo

# The browser test needs Debian's chromium; install it when we are root and it is missing.
browser:
	@if ! command -v chromium >/dev/null 2>&1; then \
	  if [ "$$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver >/dev/null; \
	  else echo "chromium not found: the browser test will be skipped (install Debian's chromium)"; fi; \
	fi

# The MQTT tests need Debian's mosquitto broker (the tests start their own on a free loopback port).
broker:
	@if ! command -v mosquitto >/dev/null 2>&1 && [ ! -x /usr/sbin/mosquitto ]; then \
	  if [ "$$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mosquitto >/dev/null; \
	  else echo "mosquitto not found: the MQTT tests will be skipped (install Debian's mosquitto)"; fi; \
	fi

# Tests run in parallel, one worker per core (at most 4), each test file on one worker: a file's tests share its
# fixtures and caches (the KITTI runs, the brokers), and every test takes its own ports and folders.
test: $(STAMP) browser broker
	$(BIN)/python -m pytest -q -p no:cacheprovider -n auto --maxprocesses 4 --dist loadfile

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy shared services

clean-venv:
	rm -rf $(VENV)
