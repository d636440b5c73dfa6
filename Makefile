# One command each, on a fresh machine with Python 3.11 and the package registries:
#   make demo   set up .venv and run the main job
#   make test   set up .venv and run linters and the whole test suite
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
OUT    ?= out

.PHONY: demo test test-socketcan test-vm sim sweep bench jitter campaign lint clean

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/hil run --out $(OUT)/run

sim: $(STAMP)
	$(BIN)/hil sim --out $(OUT)/sim

sweep: $(STAMP)
	$(BIN)/hil sweep --out $(OUT)/sweep

bench: $(STAMP)
	$(BIN)/python benchmarks/bench_sim.py --out $(OUT)/bench_sim.json

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/mypy
	$(BIN)/lint-imports

test: $(STAMP) lint
	$(BIN)/python -m pytest -n auto

# The tests that need a real vcan0, natively on Linux (the VM stage of .ci/run runs tests/socketcan
# and the lockstep plant part of the conformance suite: the whole suite is too slow under TCG).
test-socketcan: $(STAMP)
	$(BIN)/python -m pytest -m socketcan tests/socketcan tests/conformance -rs

# The SocketCAN stage of CI: one qemu VM boot with vcan0 (needs root the first time).
test-vm: $(STAMP)
	python3 scripts/ci_vm_stage.py

jitter: $(STAMP)
	$(BIN)/hil jitter --out $(OUT)/jitter

campaign: $(STAMP)
	$(BIN)/hil campaign --out $(OUT)/campaign

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache .mypy_cache .ruff_cache
