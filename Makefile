# Two entry points: `make demo` and `make test`. Both build .venv in the repository root.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
export MUJOCO_GL ?= egl

.PHONY: demo test lint venv clean

venv: $(STAMP)

$(STAMP): pyproject.toml
	@command -v $(PY) >/dev/null || { echo "need $(PY) (Python 3.11)"; exit 1; }
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	@# CPU wheel first (a few seconds); any other torch spec can pull a multi-GB CUDA build.
	@$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e ".[dev]"
	$(BIN)/pip check
	@touch $(STAMP)

test: $(STAMP)
	$(BIN)/ruff check drp_envs drp_models agents tests benchmarks
	$(BIN)/python -m pytest

demo: $(STAMP)
	$(BIN)/drp demo --out runs/demo

lint: $(STAMP)
	$(BIN)/ruff check drp_envs drp_models agents tests benchmarks

clean:
	rm -rf $(VENV) runs .pytest_cache
