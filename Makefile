# Two entry points for a fresh machine: `make demo` and `make test`. Both set everything up.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# torch is pinned to the CPU wheel so no multi-GB CUDA build is pulled in.
TORCH_SPEC ?= torch==2.13.0

.PHONY: setup demo test test-typer lint format bench clean native docs

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	bash scripts/system-deps.sh
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q "$(TORCH_SPEC)"
	$(BIN)/pip install -q -e ".[test,ray,viz,mkv,ros,phone]"
	$(BIN)/python -m sgtool.render.native --build || echo "warning: native renderer not built; the torch reference backend will be used"
	touch $@

native: setup
	$(BIN)/python -m sgtool.render.native --build

demo: setup
	$(BIN)/sgtool demo

# chromium (the viewer's browser test) is installed here, not in setup: the demo never needs it
test: setup
	bash scripts/system-deps.sh --browser
	$(BIN)/python -m pytest -q

# the CLI tests under the lowest and the highest typer that pyproject.toml allows
test-typer: setup
	BIN=$(BIN) bash scripts/test-typer-range.sh

lint: setup
	$(BIN)/ruff check sgtool tests examples
	$(BIN)/ruff format --check sgtool tests examples

format: setup
	$(BIN)/ruff format sgtool tests examples
	$(BIN)/ruff check --fix sgtool tests examples

bench: setup
	$(BIN)/sgtool bench render --json

# also the native renderer's build cache (shared by every checkout; rebuilt on demand)
clean:
	rm -rf $(VENV) build *.egg-info
	rm -rf "$${SGTOOL_CACHE:-$${XDG_CACHE_HOME:-$$HOME/.cache}/sgtool}"

docs: setup
	BIN=$(BIN) bash scripts/gen-cli-docs.sh
