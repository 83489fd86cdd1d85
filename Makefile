# cogrl: `make run` starts everything on the embedded default; `make test` runs the whole suite.
PY ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
LOCKS := requirements.lock requirements-dev.lock
STAMP := $(VENV)/.installed-$(shell cat $(LOCKS) pyproject.toml client/pyproject.toml | cksum | cut -d' ' -f1)

.PHONY: install run lint format test test-fast chaos fuzz bench bench-sim bench-loop bench-learn bench-learn-quick bench-cognition bench-warm-start bench-self-learning bench-recall bench-api bench-web bench-serve bench-torchrl clean

$(STAMP): $(LOCKS) pyproject.toml client/pyproject.toml
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	@rm -f $(VENV)/.installed-*
	$(BIN)/pip install --quiet --disable-pip-version-check -r requirements.lock -r requirements-dev.lock
	$(BIN)/pip install --quiet --disable-pip-version-check --no-deps -e client -e .
	@touch $@

install: $(STAMP)

# API on http://127.0.0.1:$${PORT:-8000}, one worker and beat, data under $${COGRL_DATA_DIR:-./data}.
run: $(STAMP)
	$(BIN)/cogrl up

# ruff (lint and format check) and mypy, configured in pyproject.toml; `make format` applies ruff's fixes.
LINTED := app sim learn worker bench client examples tests scripts
lint: $(STAMP)
	$(BIN)/ruff check $(LINTED)
	$(BIN)/ruff format --check $(LINTED)
	$(BIN)/mypy

format: $(STAMP)
	$(BIN)/ruff check --fix $(LINTED)
	$(BIN)/ruff format $(LINTED)

# Two pytest processes (pytest-xdist), a file each at a time: every process has its own database,
# queue and data directory (tests/conftest.py), and most of an e2e test is waiting on processes
# it started. TEST_WORKERS=0 runs in one process. Chaos and fuzz stay serial: they time faults.
TEST_WORKERS ?= 2
XDIST = $(if $(filter 0,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadfile)

test: $(STAMP)
	$(BIN)/pytest $(XDIST)

test-fast: $(STAMP)
	$(BIN)/pytest $(XDIST) -m "not e2e and not slow and not chaos and not fuzz"

# Faults injected into real processes (workers killed, stopped and skewed, Redis restarted, PostgreSQL cut off, two beats).
chaos: $(STAMP)
	$(BIN)/pytest -m chaos

# schemathesis against the live API with trained policies: all checks, stateful phase, two submit
# keys and an admin, and no key; a new seed each run, printed (COGRL_FUZZ_SEED=N replays it).
fuzz: $(STAMP)
	$(BIN)/pytest -m fuzz

# bench-cognition runs bench-warm-start and bench-self-learning, then the selection latency.
bench: bench-sim bench-loop bench-learn bench-cognition bench-recall bench-api bench-web bench-serve bench-torchrl

bench-sim: $(STAMP)
	$(BIN)/python -m bench.sim

# Agent-steps/s of the whole training loop per algorithm (N = 8 and 15) and crl_cbam's time to 90 %.
bench-loop: $(STAMP)
	$(BIN)/python -m bench.loop --time-to-success

bench-learn: $(STAMP)
	$(BIN)/python -m bench.learn

# crl_cbam on formation-5 and containment-8, one seed (under 30 minutes on two cores).
bench-learn-quick: $(STAMP)
	$(BIN)/python -m bench.learn --quick

bench-cognition: $(STAMP)
	$(BIN)/python -m bench.cognition

bench-warm-start: $(STAMP)
	$(BIN)/python -m bench.warm_start

bench-self-learning: $(STAMP)
	$(BIN)/python -m bench.self_learning

# Jobs with no budget through the API and a worker: cold, neighbours of the library, recall.
bench-recall: $(STAMP)
	$(BIN)/python -m bench.recall

bench-api: $(STAMP)
	$(BIN)/python -m bench.api

# Server-side render time of the dashboard's pages at 10,000 cases and 1,000 jobs.
bench-web: $(STAMP)
	$(BIN)/python -m bench.web

# TorchRL's MAPPO (examples/torchrl_mappo.py) on formation-5 at our budget and seeds: docs/results.md.
bench-torchrl: $(STAMP)
	$(BIN)/python -m bench.torchrl_peer

# Acting with a policy: onnxruntime beside torch eager (one step of 15 agents, batches) and POST .../act.
bench-serve: $(STAMP)
	$(BIN)/python -m bench.serve

clean:
	rm -rf $(VENV) data .pytest_cache
