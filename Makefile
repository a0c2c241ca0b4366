# Two commands set up and run everything on a fresh machine:
#   make quickstart   create .venv, install bevkit, run the main job at a small default
#   make test         create .venv, install bevkit with its test extras, run the test suite
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: quickstart test install bench clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch and torchvision pinned to the pair that installs offline on the reference machine
	$(BIN)/pip install -q torch==2.14.1 torchvision==0.29.1
	$(BIN)/pip install -q -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

quickstart: $(STAMP)
	$(BIN)/bevkit quickstart --out reports/quickstart

test: $(STAMP)
	$(BIN)/python -m pytest -n 2 tests

bench: $(STAMP)
	$(BIN)/python tools/bench_sim.py --json

clean:
	rm -rf $(VENV) reports/quickstart
