# make serve: create .venv, install, serve the bundled default model on :8000.
# make test:  create .venv, install, lint, run the test suite.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
HOST   ?= 0.0.0.0
PORT   ?= 8000

.PHONY: venv serve test lint openapi bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# The CPU wheel first: an unpinned torch would pull a multi-GB CUDA build.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[train,dev]'
	touch $(STAMP)

venv: $(STAMP)

serve: $(STAMP)
	$(VENV)/bin/dbstereo serve --host $(HOST) --port $(PORT)

lint: $(STAMP)
	$(PY) -m ruff check dbstereo service tests bench

test: $(STAMP) lint
	$(PY) -m pytest

openapi: $(STAMP)
	$(PY) -m service.openapi > openapi.yaml

bench: $(STAMP)
	$(PY) -m bench.latency
	$(PY) -m bench.service

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
