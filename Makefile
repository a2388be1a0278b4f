# Two entry points for a fresh machine: `make demo` and `make test`.
# Both create .venv and install the CPU build of PyTorch (no GPU is needed here).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
TORCH_VERSION ?= 2.13.0

.PHONY: setup demo test test-timm test-cars fuzz bench bench-tf clean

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

# rsadapt as a dense-matching method of CNES CARS (plugins/rsadapt_cars, docs/cars.md), in a third venv: cars
# (~1.7 GB, ~1.5 min to install) never enters .venv. The CPU torch first (cars brings none; an open range would
# pull the CUDA build), then rsadapt[cars]. RSADAPT_REQUIRE_CARS makes a cars that fails to import an error, not a
# skip; the pipeline tests run CARS end to end on ../shared/data/cars-gizeh (skipped where it is absent).
CARS_VENV := .venv-cars

$(CARS_VENV)/bin/rsadapt: pyproject.toml
	test -x $(CARS_VENV)/bin/python || $(PYTHON) -m venv $(CARS_VENV)
	$(CARS_VENV)/bin/python -m pip install --quiet --upgrade pip
	$(CARS_VENV)/bin/python -m pip install --quiet "torch==$(TORCH_VERSION)"
	$(CARS_VENV)/bin/python -m pip install --quiet -e ".[cars]" "pytest>=7"
	touch $(CARS_VENV)/bin/rsadapt

test-cars: $(CARS_VENV)/bin/rsadapt
	RSADAPT_REQUIRE_CARS=1 OMP_NUM_THREADS=1 $(CARS_VENV)/bin/python -m pytest -q -p no:cacheprovider tests/cars

# Lint (CI runs it): ruff with ruff.toml (the rules the code follows), then vulture for unused definitions
# (vulture_whitelist.py: what it cannot see used). Both pinned; installed into .venv on first use.
RUFF_VERSION ?= 0.17.7
VULTURE_VERSION ?= 2.16
.PHONY: lint
lint: setup
	$(BIN)/python -m pip install --quiet "ruff==$(RUFF_VERSION)" "vulture==$(VULTURE_VERSION)"
	$(BIN)/ruff check .
	$(BIN)/vulture rsadapt plugins tests benchmarks docs vulture_whitelist.py --exclude "plugins/rsadapt_cars,tests/cars" \
		--ignore-decorators "@pytest.fixture,@hookimpl,@rsadapt.hookimpl" --ignore-names "pytestmark,local_metadata"

# The fuzz tests of the readers and parsers with many random examples (CI runs 30 fixed ones per target).
FUZZ_EXAMPLES ?= 2000
fuzz: setup
	RSADAPT_FUZZ_EXAMPLES=$(FUZZ_EXAMPLES) RSADAPT_FUZZ_RANDOM=1 $(BIN)/python -m pytest -q -p no:cacheprovider tests/test_fuzz.py

bench: setup
	$(BIN)/python benchmarks/bench_models.py

# rsadapt's ports of Sheng029's Keras networks (DSMNet, StereoNet, DenseMapNet) against the authors' own
# TensorFlow code: TensorFlow lives only in .venv-tf (never imported by rsadapt or CI), and their code is
# a checkout that you clone (it is not part of rsadapt):
#   git clone https://github.com/Sheng029/StereoMatchingRemoteSensing ../StereoMatchingRemoteSensing
TF_VENV := .venv-tf
TF_VERSION ?= 2.21.0
AUTHORS_CODE ?= ../StereoMatchingRemoteSensing
BENCH_TF_ARGS ?= --runs 3 --threads 2 --check-golden

$(TF_VENV)/bin/bench-tf-deps:
	test -x $(TF_VENV)/bin/python || $(PYTHON) -m venv $(TF_VENV)
	$(TF_VENV)/bin/python -m pip install --quiet --upgrade pip
	$(TF_VENV)/bin/python -m pip install --quiet "tensorflow-cpu==$(TF_VERSION)" "tf-keras==$(TF_VERSION)" \
		h5py tifffile safetensors numpy
	touch $(TF_VENV)/bin/bench-tf-deps

bench-tf: setup $(TF_VENV)/bin/bench-tf-deps
	$(BIN)/python benchmarks/bench_keras.py --authors-code $(AUTHORS_CODE) --tf-python $(TF_VENV)/bin/python $(BENCH_TF_ARGS)

clean:
	rm -rf $(VENV) $(TIMM_VENV) $(TF_VENV) $(CARS_VENV) demo-out .pytest_cache
