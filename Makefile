# Two entry points for a fresh machine: `make demo` and `make test`.
# Both create .venv and install the CPU build of PyTorch (no GPU is needed here).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
TORCH_VERSION ?= 2.13.0

.PHONY: setup demo test fuzz bench clean

$(BIN)/rsadapt: pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet "torch==$(TORCH_VERSION)"
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $(BIN)/rsadapt

setup: $(BIN)/rsadapt

demo: setup
	$(BIN)/rsadapt demo --out demo-out

test: setup
	$(BIN)/python -m pytest -q

# The fuzz tests of the readers and parsers with many random examples (CI runs 30 fixed ones per target).
FUZZ_EXAMPLES ?= 2000
fuzz: setup
	RSADAPT_FUZZ_EXAMPLES=$(FUZZ_EXAMPLES) RSADAPT_FUZZ_RANDOM=1 $(BIN)/python -m pytest -q -p no:cacheprovider tests/test_fuzz.py

bench: setup
	$(BIN)/python benchmarks/bench_models.py

clean:
	rm -rf $(VENV) demo-out .pytest_cache
