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

.PHONY: install demo test faults clean-demo system-deps locator-weights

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

# Debian packages some tests need (headless Chromium for the report check, dcm2niix for the DICOM
# geometry check, a one-node SLURM cluster for the profile test). Installed only when missing and
# when we are root with apt;
# otherwise those tests skip with the reason.
SYSTEM_PACKAGES := chromium slurm-wlm munge dcm2niix
system-deps:
	@missing=""; for p in $(SYSTEM_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -z "$$missing" ]; then exit 0; fi; \
	if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	  echo "installing Debian packages:$$missing"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null; \
	else echo "note: not installing$$missing (needs root and apt-get); the tests that need them will skip"; fi

test: install system-deps
	PATH="$(abspath $(BIN)):$$PATH" $(BIN)/python -m pytest -q --durations=25

# SIGKILL the tiny DAG at 5 points, rerun, compare with an uninterrupted run (about 10 min on
# 2 cores); the table goes to benchmarks/results_faults.md
faults: install
	PATH="$(abspath $(BIN)):$$PATH" $(BIN)/python benchmarks/fault_kill.py --kills 5 \
	  --out "$$(mktemp -d /tmp/kidmesh-faults.XXXXXX)" -o benchmarks/results_faults.md

# The shipped kidney locator from a fresh clone (kidmesh/assets/LOCATOR_CARD.md): the training
# scenes, a first run on urogram contrasts, a second from its best weights with 30 % of the images
# in random contrasts. Hours on 2 cores; every step is resumable (rerun the target).
LOCATOR_RUN1_STEPS ?= 3000
LOCATOR_RUN2_STEPS ?= 1250
locator-weights: install
	test -f data/synth_train/scenes.tsv || $(BIN)/kidmesh synth --out data/synth_train --patients 160 --seed 1
	$(BIN)/kidmesh train-locator --scenes data/synth_train --out runs/locator --steps $(LOCATOR_RUN1_STEPS) \
	  $$(test -f runs/locator/checkpoints/last.pt && echo --resume)
	$(BIN)/kidmesh train-locator --scenes data/synth_train --out runs/locator_fc --steps $(LOCATOR_RUN2_STEPS) \
	  --init-from runs/locator/best.pt --free-contrast 0.3 --learning-rate 3e-4 \
	  $$(test -f runs/locator_fc/checkpoints/last.pt && echo --resume)
	@echo "weights: runs/locator_fc/best.pt (copy with its .sha256 to kidmesh/assets/kidmesh_locator.pt)"

clean-demo:
	rm -rf results demo_data .snakemake
