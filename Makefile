# The two commands of the README.  Both work on a fresh machine with Python 3.11+, pip and make.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
export NUMBA_CACHE_DIR := $(CURDIR)/.numba_cache
export MNS_CHROMIUM ?= /usr/bin/chromium

.PHONY: run test lint typecheck warm unit browser chromium fuzz soak bench clean venv

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[test,design]'
	touch $(STAMP)

venv: $(STAMP)

run: $(STAMP)
	$(BIN)/mns serve --config configs/suite.toml

chromium:
	@if command -v chromium >/dev/null 2>&1; then echo "chromium: $$(command -v chromium)"; \
	elif [ "$$(id -u)" = 0 ]; then apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; \
	else echo "chromium missing: run 'sudo apt-get install chromium'"; exit 1; fi

lint: $(STAMP)
	$(BIN)/ruff check servo twin app tests
	$(BIN)/ruff format --check servo twin app tests

typecheck: $(STAMP)
	$(BIN)/mypy

unit: $(STAMP)
	$(BIN)/python -m pytest -q -m "not browser" --timeout=900

browser: $(STAMP) chromium
	$(BIN)/python -m pytest -q -m browser --timeout=900

# numba's cache filled before the tests: a server's planning thread compiling a path its
# warm-up did not take holds the GIL for seconds (leases lost in a fresh clone's run)
warm: $(STAMP)
	$(BIN)/python -m twin.soak --minutes 0.5 --seed 3 >/dev/null 2>&1

# The offline physics (servo/, twin/: no wall clock, no console server) on both cores, a
# module per worker; then the servers and the browser, whose leases and stops run on wall
# time, one at a time with nothing beside them.  Both runs report; either failing fails;
# a Ctrl-C in the first ends it there (pytest's exit 2: interrupted, or tests that could
# not be collected).
# (--output-sync: GNU make 4, as Debian's.)
# (--durations: the slowest tests named in the log, where the 20 minutes of CI go.)
OFFLINE := tests/servo tests/twin
test: $(STAMP) chromium
	$(MAKE) --no-print-directory -j3 --output-sync lint typecheck warm
	rc=0; \
	$(BIN)/python -m pytest -q --timeout=900 --durations=10 -n 2 --dist loadfile $(OFFLINE) || rc=$$?; \
	if [ $$rc -eq 2 ]; then exit 2; fi; \
	$(BIN)/python -m pytest -q --timeout=900 --durations=15 tests $(OFFLINE:%=--ignore=%) || rc=$$?; \
	exit $$rc

fuzz: $(STAMP)
	MNS_FUZZ_EXAMPLES=1000 MNS_FUZZ_IK_EXAMPLES=50 $(BIN)/python -m pytest -q tests/app/test_schemathesis.py tests/app/test_ws_fuzz.py --timeout=7200

soak: $(STAMP)
	$(BIN)/python -m twin.soak --minutes 60

bench: $(STAMP)
	$(BIN)/mns bench

clean:
	rm -rf $(VENV) .numba_cache .pytest_cache .mypy_cache .ruff_cache
