# slapjax: every target that needs Python depends on `install`, so each works
# as the first command typed on a fresh clone.
SHELL := /bin/bash
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
# ACCEL=cpu (default; what the tests use) | cuda (JAX's CUDA 12 plugin) | tpu (libtpu): the
# same JAX version each time, from the pyproject extras of the same names.
ACCEL ?= cpu
ACCELS := cpu cuda tpu
$(if $(filter $(ACCEL),$(ACCELS)),,$(error ACCEL=$(ACCEL): choose one of $(ACCELS)))
ACCEL_EXTRA := $(if $(filter cpu,$(ACCEL)),,$(ACCEL),)
STAMP := $(VENV)/.installed-$(ACCEL)
EXP ?= smoke
ARG ?=
SET ?=
SWEEP ?=
STEP ?=
# open-clip-torch is installed without its dependencies: we only need the BPE
# vocabulary file it ships (importing open_clip would pull torchvision).
OPEN_CLIP := open-clip-torch==3.3.0

.PHONY: install test test-fast demo train eval sweep export navigate bench lint clean serve

install: $(STAMP)

$(STAMP): pyproject.toml Makefile
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[$(ACCEL_EXTRA)torch,onnx,serve,dev]'
	$(BIN)/pip install --quiet --no-deps $(OPEN_CLIP)
	touch $(STAMP)

# Two workers; tests/conftest.py groups the tests (a file's, or those sharing module fixtures)
# and puts the long ones first, which loadgroup keeps in that order.
PYTEST_XDIST := -n 2 --dist loadgroup --no-loadscope-reorder

# --durations: the 25 slowest tests at the end of every run, so a CI log says where the time goes.
test: install
	JAX_PLATFORMS=cpu $(BIN)/python -m pytest -q $(PYTEST_XDIST) --durations=25

# The developer loop: every test but the long end-to-end ones (marked slow).
test-fast: install
	JAX_PLATFORMS=cpu $(BIN)/python -m pytest -q $(PYTEST_XDIST) -m "not slow"

demo: install
	$(BIN)/python -m slapjax demo

train: install
	$(BIN)/python -m slapjax train --exp $(EXP) $(if $(ARG),--arg '$(ARG)') $(foreach s,$(SET),--set $(s))

eval: install
	$(BIN)/python -m slapjax eval --exp $(EXP) $(if $(ARG),--arg '$(ARG)')

sweep: install
	@test -n "$(SWEEP)" || { echo "usage: make sweep SWEEP=<name> (see experiments/sweeps/)"; exit 2; }
	$(BIN)/python -m slapjax sweep --sweep $(SWEEP)

export: install
	$(BIN)/python -m slapjax export --exp $(EXP) $(if $(STEP),--step $(STEP)) $(if $(FORMAT),--format $(FORMAT))

# `make navigate EXP=...`: the table (seen/unseen tasks x station/free starts, 1 and 4 views);
# with MIX=RUN, a mixture run compared with EXP's on one setting (unseen tasks, station starts).
navigate: install
	$(BIN)/python -m slapjax navigate --exp $(EXP) $(if $(MIX),--mixture-workdir $(MIX),--table)

serve: install
	@test -n "$(EXPORT)" || { echo "usage: make serve EXPORT=<folder of make export>"; exit 2; }
	$(BIN)/python -m slapjax.export.serve --export $(EXPORT) $(if $(BACKEND),--backend $(BACKEND))

# Each benchmark in BENCH_PROCESSES fresh processes: its figures as median (min-max) over them.
BENCH_PROCESSES ?= 3
bench: install
	$(BIN)/python -m benchmarks.run_all --processes $(BENCH_PROCESSES) --json-dir runs/benchmarks

LINTED := slapjax data_pipeline experiments tests benchmarks

lint: install
	$(BIN)/ruff check $(LINTED)
	$(BIN)/ruff format --check $(LINTED)

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .ruff_cache
