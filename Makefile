# One command each, on a fresh machine with Python 3.11 and the package registries:
#   make demo   set up .venv and run the main job
#   make test   set up .venv and run linters and the whole test suite
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
OUT    ?= out

.PHONY: demo test sim sweep bench lint clean

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/hil sim --out $(OUT)/sim

sim: demo

sweep: $(STAMP)
	$(BIN)/hil sweep --out $(OUT)/sweep

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_sim.py --out $(OUT)/bench_sim.json

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy

test: $(STAMP) lint
	$(BIN)/python -m pytest -n auto

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache .mypy_cache .ruff_cache
