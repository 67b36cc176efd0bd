# make help lists the targets. Every Python command runs in .venv, made once by `make setup`.
SHELL := /bin/bash
.DELETE_ON_ERROR:
.DEFAULT_GOAL := help

VENV := .venv
BIN := $(VENV)/bin
PREPARE := $(BIN)/prepare
DATASET ?= sample
RAW ?= build/sample-raw
WORK ?= build/sample
JOBS ?=
JOBS_FLAG := $(if $(JOBS),--jobs $(JOBS))

help: ## List the targets
	@grep -E '^[a-zA-Z_-]+:.*## ' $(MAKEFILE_LIST) | awk 'BEGIN {FS = ":.*## "}; {printf "  %-12s %s\n", $$1, $$2}'

# The index torch was installed from, when one was given: `make setup TORCH_INDEX=...` with another one (or
# on a .venv that `make demo` or `make test` built from PyPI) reinstalls torch, the same pinned version, from it.
TORCH_STAMP := $(VENV)/.torch-index
INSTALLED_INDEX := $(shell cat $(TORCH_STAMP) 2>/dev/null)

setup: $(VENV)/.installed ## Create .venv and install the package with its test extras; TORCH_INDEX= takes torch from that index (PyTorch's CPU wheels: README)
ifneq ($(TORCH_INDEX),)
ifneq ($(TORCH_INDEX),$(INSTALLED_INDEX))
	$(BIN)/pip install --quiet --force-reinstall --no-deps -c constraints.txt --index-url $(TORCH_INDEX) torch
	echo '$(TORCH_INDEX)' > $(TORCH_STAMP)
endif
endif

$(VENV)/.installed: setup.cfg pyproject.toml constraints.txt
	python3 -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -c constraints.txt $(if $(TORCH_INDEX),--extra-index-url $(TORCH_INDEX)) -e '.[test]'
	$(if $(TORCH_INDEX),echo '$(TORCH_INDEX)' > $(TORCH_STAMP))
	touch $@

build/sample-raw/.complete: $(VENV)/.installed $(wildcard prepare/sample/*.py)
	rm -rf build/sample-raw
	$(PREPARE) sample --dataset charades --out build/sample-raw
	touch $@

# The stages decide themselves what is stale: their fingerprints cover every raw file and parameter,
# which Make cannot see cheaply, so `prepare` is always asked and does no work when nothing changed.
prepare: $(VENV)/.installed $(if $(filter build/sample-raw,$(RAW)),build/sample-raw/.complete) ## Prepare RAW into WORK [DATASET= RAW= WORK= JOBS=]
	$(PREPARE) run --dataset $(DATASET) --raw $(RAW) --work $(WORK) $(JOBS_FLAG)

demo: prepare ## Prepare the embedded sample and print a summary
	$(PREPARE) inspect --work $(WORK)

RUN ?= build/runs/sample
train: prepare ## Train RTVAE-Multi briefly on WORK's shards (450 steps: stages/train-short.toml) and generate one sequence [RUN= DEVICE=]
	$(PREPARE) train --shards $(WORK)/shards --out $(RUN) --config stages/train-short.toml --force $(if $(DEVICE),--device $(DEVICE))
	$(PREPARE) evaluate --checkpoint $(RUN)/checkpoint.pt --shards $(WORK)/shards
	$(PREPARE) generate --checkpoint $(RUN)/checkpoint.pt --actions c097,c151,c083 --frames 300 --out $(RUN)/walk-sit-reach.npz
	$(PREPARE) generate --checkpoint $(RUN)/checkpoint.pt --actions c097,c151,c083 --frames 300 --out $(RUN)/walk-sit-reach.bvh

EVAL_RAW ?= build/eval-raw
EVAL ?= build/eval
PAPER ?= build/paper
$(EVAL_RAW)/.complete: $(VENV)/.installed $(wildcard prepare/sample/*.py)
	rm -rf $(EVAL_RAW)
	$(PREPARE) sample --dataset charades --profile eval --out $(EVAL_RAW) $(JOBS_FLAG)
	touch $@

PROFILE ?= cpu
SUBSET ?=
paper: $(EVAL_RAW)/.complete ## The paper's tables 2-6 and figure 5 on the evaluation sample (cpu: under 2 hours on 2 cores, 113 min measured; PROFILE=gpu DEVICE=cuda: ~10 min on one H100) [PAPER= PROFILE= DEVICE= SUBSET=]
	$(PREPARE) run --dataset charades --raw $(EVAL_RAW) --work $(EVAL) --no-report $(JOBS_FLAG)
	$(PREPARE) paper --shards $(EVAL)/shards --out $(PAPER) --profile $(PROFILE) $(if $(SUBSET),--subset-shards $(SUBSET)) $(if $(DEVICE),--device $(DEVICE))

# pytest workers (pytest-xdist); each takes a whole test file at a time, so that a file's fixtures are made once
TEST_JOBS ?= 2
test: $(VENV)/.installed ## Run the tests (the full suite, as CI does) in two workers, a test file at a time [TEST_JOBS=]
	$(BIN)/pytest -q -n $(TEST_JOBS) --dist loadfile

test-fast: $(VENV)/.installed ## The fast lane for the edit-test loop: the tests that prepare no dataset and train no model
	$(BIN)/pytest -q -m "not slow"

bench: $(VENV)/.installed ## Each stage's frames/s at 1 and 2 jobs and on a LocalCluster, warm and cold, beside the floor
	$(BIN)/python bench/bench_prepare.py

bench-scale: $(VENV)/.installed ## Prepare a synthetic dataset of up to 1,000,000 frames (as the disk allows): rate, memory, 8M-frame estimate [FRAMES=]
	$(BIN)/python bench/bench_scale.py $(if $(FRAMES),--frames $(FRAMES))

bench-train: prepare ## Time generation (100 to 100,000 frames) and training of RTVAE-Multi beside ACTOR-Multi
	$(BIN)/python bench/bench_train.py --shards $(WORK)/shards $(if $(DEVICE),--device $(DEVICE))

clean: ## Remove build outputs (not .venv)
	rm -rf build

.PHONY: help setup prepare demo train paper test test-fast bench bench-scale bench-train clean
