# Two entry points do everything on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3.11
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp

.PHONY: demo test lint bench pretrained clean-venv

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade-strategy only-if-needed -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/microdepth demo --out runs/demo

test: $(STAMP)
	$(BIN)/lint-imports
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks
	$(BIN)/mypy

# The shipped simulator-pretrained start (docs/pretrained.md): about an hour on 1 core.
pretrained: $(STAMP)
	$(BIN)/microdepth pretrain --data data/pretrain --out runs/pretrained

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_physics.py

clean-venv:
	rm -rf $(VENV)
