# Two set-up commands: `make run` and `make test`. Both build .venv from scratch when it is missing.
PY ?= python3
# e.g. TORCH_INDEX=https://download.pytorch.org/whl/cpu where the default torch wheel is a CUDA build
TORCH_INDEX ?=
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test lint bench clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install --upgrade pip
	# torch first, pinned, so the package's torch>=2.3 range pulls nothing newer (no multi-GB CUDA build)
	$(BIN)/pip install torch==2.13.0 $(if $(TORCH_INDEX),--index-url $(TORCH_INDEX))

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install -e '.[test]'
	touch $(STAMP)

run: $(STAMP)
	$(BIN)/flockrl run --out runs/main

test: $(STAMP)
	$(BIN)/python -m pytest -q

# static checks (not part of `make test`)
lint: $(STAMP)
	$(BIN)/pip install -q -e '.[lint]' 'torch==2.13.0'
	$(BIN)/ruff check src tests benchmarks examples
	$(BIN)/mypy src

bench: $(STAMP)
	# the peers (mpe2, vmas, agilerl), with torch held at the pinned release
	$(BIN)/pip install -e '.[bench]' 'torch==2.13.0'
	$(BIN)/python benchmarks/suite.py

clean:
	rm -rf $(VENV) runs report
