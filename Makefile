# Two commands do all set-up on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
# torch is the CPU build by default: a torch wheel in pip's find-links folder (an offline box with a local
# wheel) is taken first, with no network; otherwise it comes from the official CPU wheel index, so a laptop
# does not pull plain PyPI's CUDA build (several GB). On a CUDA machine name the wheel index, e.g.
#   make demo PIP_TORCH_ARGS="--index-url https://download.pytorch.org/whl/cu126"
TORCH_SPEC ?= torch==2.13.0
TORCH_CPU_INDEX ?= https://download.pytorch.org/whl/cpu
PIP_TORCH_ARGS ?=
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: venv demo test test-isa test-slow lint format clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	if [ -n "$(PIP_TORCH_ARGS)" ]; then \
	  $(BIN)/python -m pip install --quiet $(PIP_TORCH_ARGS) "$(TORCH_SPEC)"; \
	elif $(BIN)/python -m pip install --quiet --no-index --no-deps "$(TORCH_SPEC)" 2>/dev/null; then \
	  echo "torch: the local wheel in pip's find-links"; $(BIN)/python -m pip install --quiet "$(TORCH_SPEC)"; \
	else \
	  echo "torch: CPU build from $(TORCH_CPU_INDEX)"; \
	  $(BIN)/python -m pip install --quiet --index-url "$(TORCH_CPU_INDEX)" "$(TORCH_SPEC)"; \
	fi
	$(BIN)/python -m pip install --quiet -e ".[dev,data]"
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(BIN)/fsd-service demo

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

format: $(STAMP)
	$(BIN)/ruff format .
	$(BIN)/ruff check --fix .

test: $(STAMP) lint
	$(BIN)/python -m pytest -q $(PYTEST_ARGS) || [ $$? -eq 5 ]

# The metric-pinning and precision tests again as the AVX2-only box runs them (any x86 CPU can emulate it),
# and with torch's baseline kernels, at one thread; `make test-isa PYTEST_ARGS=` runs the whole suite so.
ISA_TESTS ?= tests/test_shipped_metrics.py tests/test_hardware.py tests/test_evaluate.py
test-isa: $(STAMP)
	ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2 OMP_NUM_THREADS=1 $(BIN)/python -m pytest -q $(ISA_TESTS) $(PYTEST_ARGS)
	ATEN_CPU_CAPABILITY=default ONEDNN_MAX_CPU_ISA=SSE41 OMP_NUM_THREADS=2 $(BIN)/python -m pytest -q $(ISA_TESTS) $(PYTEST_ARGS)

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow $(PYTEST_ARGS)

clean:
	rm -rf $(VENV) build *.egg-info
