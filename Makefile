# Two entry points for a fresh machine: `make demo` and `make test`.
# Both create .venv and install the CPU build of PyTorch (no GPU is needed here).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
TORCH_VERSION ?= 2.13.0

.PHONY: setup demo test test-timm fuzz bench clean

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

# gwc_timm on real timm backbones, in a second venv: PyPI's torchvision matches only the CUDA builds of
# torch (they run on a CPU), so timm cannot share .venv's CPU torch. RSADAPT_REQUIRE_TIMM makes a timm
# that fails to import an error, not a skip; RSADAPT_OTHER_PYTHON (.venv, no timm) checks cards both ways.
TIMM_VENV := .venv-timm
TIMM_TORCH_VERSION ?= 2.14.1
TIMM_TORCHVISION_VERSION ?= 0.29.1

$(TIMM_VENV)/bin/rsadapt: pyproject.toml
	test -x $(TIMM_VENV)/bin/python || $(PYTHON) -m venv $(TIMM_VENV)
	$(TIMM_VENV)/bin/python -m pip install --quiet --upgrade pip
	$(TIMM_VENV)/bin/python -m pip install --quiet "torch==$(TIMM_TORCH_VERSION)" "torchvision==$(TIMM_TORCHVISION_VERSION)"
	$(TIMM_VENV)/bin/python -m pip install --quiet -e ".[dev,timm]"
	touch $(TIMM_VENV)/bin/rsadapt

test-timm: setup $(TIMM_VENV)/bin/rsadapt
	RSADAPT_REQUIRE_TIMM=1 RSADAPT_OTHER_PYTHON="$(abspath $(BIN)/python)" $(TIMM_VENV)/bin/python -m pytest -q tests/test_gwc_timm.py

# The fuzz tests of the readers and parsers with many random examples (CI runs 30 fixed ones per target).
FUZZ_EXAMPLES ?= 2000
fuzz: setup
	RSADAPT_FUZZ_EXAMPLES=$(FUZZ_EXAMPLES) RSADAPT_FUZZ_RANDOM=1 $(BIN)/python -m pytest -q -p no:cacheprovider tests/test_fuzz.py

bench: setup
	$(BIN)/python benchmarks/bench_models.py

clean:
	rm -rf $(VENV) $(TIMM_VENV) demo-out .pytest_cache
