# KidMesh: two commands for a newcomer.
#   make demo   install into .venv, then run the whole Snakemake workflow on the synthetic demo patient
#   make test   install into .venv, then run the whole test suite
# TORCH selects the PyTorch build, installed before the project (default: the CPU wheel).
#   make demo TORCH="torch==2.13.0 --index-url https://download.pytorch.org/whl/cu128"
PYTHON ?= python3
VENV   ?= .venv
TORCH  ?= torch==2.13.0
CORES  ?= 2
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.kidmesh-installed

.PHONY: install demo test clean-demo

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q $(TORCH)
	$(BIN)/python -m pip install -q -e ".[test]"
	touch $@

install: $(STAMP)

demo: install
	PATH="$(abspath $(BIN)):$$PATH" $(BIN)/snakemake --profile workflow/profiles/default --cores $(CORES)
	@echo "Demo results: results/ (per-patient reports: results/<patient>/report.html)"

test: install
	PATH="$(abspath $(BIN)):$$PATH" $(BIN)/python -m pytest -q

clean-demo:
	rm -rf results demo_data .snakemake
