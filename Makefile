# Every target does its own set-up: a venv in .venv with the project installed.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
OUT ?= runs/default
JOB ?= configs/end_milling_al2024.yaml

.PHONY: run test bench check clean presets

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	touch $(STAMP)

## Simulate the default cutting job on the simulated bench and print its summary.
run: $(STAMP)
	$(BIN)/arsc-rt simulate $(JOB) --fast --out $(OUT)

## Install what the tests need and run them.
test: $(STAMP)
	$(BIN)/python -m pytest -q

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
