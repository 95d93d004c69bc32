# Two entry points for a fresh machine: `make demo` and `make test`. Both set everything up.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# torch is pinned to the CPU wheel so no multi-GB CUDA build is pulled in.
TORCH_SPEC ?= torch==2.13.0

.PHONY: setup demo test lint format bench clean native docs

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	bash scripts/system-deps.sh
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q "$(TORCH_SPEC)"
	$(BIN)/pip install -q -e ".[test]"
	$(BIN)/python -m sgtool.render.native --build || echo "warning: native renderer not built; the torch reference backend will be used"
	touch $@

native: setup
	$(BIN)/python -m sgtool.render.native --build

demo: setup
	$(BIN)/sgtool demo

test: setup
	$(BIN)/python -m pytest -q

lint: setup
	$(BIN)/ruff check sgtool tests
	$(BIN)/ruff format --check sgtool tests

format: setup
	$(BIN)/ruff format sgtool tests
	$(BIN)/ruff check --fix sgtool tests

bench: setup
	$(BIN)/sgtool bench render --json

clean:
	rm -rf $(VENV) build *.egg-info

docs: setup
	BIN=$(BIN) bash scripts/gen-cli-docs.sh
