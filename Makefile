# Every target does its own set-up: a venv in .venv with the project installed.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
OUT ?= runs/default
JOB ?= configs/end_milling_al2024.yaml

.PHONY: run test quick lint bench check clean presets linuxcnc

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[plot,test]'
	touch $(STAMP)

## Simulate the default cutting job on the simulated bench, draw its figures and print its summary.
run: $(STAMP)
	$(BIN)/arsc-rt simulate $(JOB) --out $(OUT)

## Install what the tests need (LinuxCNC too), lint, and run every test on two workers (pytest-xdist);
## the real-time tests (LinuxCNC among them) share one xdist group: one worker runs them one after another.
test: lint linuxcnc
	$(BIN)/python -m pytest -q -p xdist -n 2 --dist loadgroup

## The quick loop while editing: every test not marked slow (under a minute).
quick: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow"

## ruff (lint and format) on the repository, mypy on the control core and the backend contract.
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy arsc_rt/control hal/base.py

## Run every benchmark in bench/ and print one table.
bench: $(STAMP)
	$(BIN)/python bench/run_all.py

## Validate every shipped config.
check: $(STAMP)
	for f in configs/*.yaml; do $(BIN)/arsc-rt check $$f || exit 1; done

clean:
	rm -rf $(VENV) runs .pytest_cache

## Regenerate the cutting preset from measurements: learning cuts + automatic robust design.
presets: $(STAMP)
	$(BIN)/arsc-rt tune configs/sources/end_milling_al2024.yaml --out configs/end_milling_al2024.yaml
	for f in configs/hil_serial.yaml configs/hil_can.yaml; do \
	  $(BIN)/python -c "import sys; from arsc_rt.commission import sync_sections; sync_sections(*sys.argv[1:])" \
	    configs/end_milling_al2024.yaml $$f || exit 1; done

## LinuxCNC (linuxcnc-uspace) for the LinuxCNC tests: installed with apt-get when missing. Where it
## cannot be installed (no root, no apt-get, no package), the LinuxCNC tests skip and say so.
linuxcnc:
	@if command -v linuxcnc >/dev/null 2>&1; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	  apt-get install -y --no-install-recommends linuxcnc-uspace \
	  || { apt-get update && apt-get install -y --no-install-recommends linuxcnc-uspace; } \
	  || echo "linuxcnc-uspace cannot be installed here: the LinuxCNC tests will skip"; \
	else echo "linuxcnc-uspace is missing and cannot be installed without root and apt-get: the LinuxCNC tests will skip"; fi
