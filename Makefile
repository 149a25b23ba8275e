# `make demo` and `make test` do all set-up themselves: they only need Python 3.11 or 3.12.
PYTHON ?= python3
# Extra package index for torch, e.g. the CPU-only build (README, "Installing"); empty: PyPI's build.
TORCH_INDEX ?=
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo ablate test lint install clean

# The range pyproject.toml's requires-python states: constraints.txt pins 3.11+ packages (polars, scipy),
# and numpy < 2 (held by nuscenes-devkit) has no wheel for 3.13.
$(STAMP): pyproject.toml constraints.txt
	@$(PYTHON) -c 'import sys; v = sys.version_info[:2]; sys.exit(0 if (3, 11) <= v <= (3, 12) else "error: DAWN needs Python 3.11 or 3.12, $(PYTHON) is %d.%d; run make PYTHON=python3.12 (or python3.11)" % v)'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c constraints.txt $(if $(TORCH_INDEX),--extra-index-url $(TORCH_INDEX)) -e ".[all,dev]"
	touch $(STAMP)

install: $(STAMP)

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

lint: $(STAMP)
	$(BIN)/ruff check .

demo: $(STAMP)
	PATH="$(abspath $(BIN)):$$PATH" bash scripts/demo.sh

# the seed's ablation tables, one trained model per row, from the demo's stage 1-3 checkpoints
ablate: $(STAMP)
	PATH="$(abspath $(BIN)):$$PATH" bash scripts/ablate.sh

clean:
	rm -rf $(VENV) demo_out
