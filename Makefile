# Every target does its own set-up: a venv in .venv with the project installed.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
OUT ?= runs/default
JOB ?= configs/end_milling_al2024.yaml

.PHONY: run test quick lint bench check clean presets

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[plot,test]'
	touch $(STAMP)

## Simulate the default cutting job on the simulated bench, draw its figures and print its summary.
run: $(STAMP)
	$(BIN)/arsc-rt simulate $(JOB) --out $(OUT)

## Install what the tests need, lint, and run every test.
test: lint
	$(BIN)/python -m pytest -q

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
