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

.PHONY: venv demo test test-isa test-slow lint format bench acceptance soak clean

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

# The quick product benchmarks on the shipped weights, a few minutes (docs/BENCHMARKS.md): detector latency on the
# AV2 sweep, a batch of 4 against 4 calls, FSD against dense across ranges. Results go to $(BENCH_OUT), not docs/.
# The real clouds come from the folder FSD_REAL_DATA names (docs/ARCHITECTURE.md, "Real data"); without it,
# simulated ones. The service suites below take their KITTI scans from it the same way.
BENCH_OUT ?= runs/bench
bench: $(STAMP)
	mkdir -p $(BENCH_OUT)
	$(BIN)/fsd bench latency --checkpoint fsd/weights/cpu.pt --runs 10 --json $(BENCH_OUT)/latency_cpu.json
	$(BIN)/python benchmarks/bench_batch.py --threads 2 --rounds 7 --json $(BENCH_OUT)/batch_cpu.json
	$(BIN)/fsd bench range --fsd fsd/weights/cpu.pt --json $(BENCH_OUT)/range.json --png $(BENCH_OUT)/range_scaling.png

# The service acceptance suites of issue 13 (docs/BENCHMARKS.md, "Running them"), each against a real worker process
# at one torch thread, with the settings documented there; fuzz, overload and soak exit non-zero on a failed check.
# `make acceptance`: R1 fuzz, R2 overload (4 and 6 sensors), the service benchmark, about 8 minutes.
# `make soak`: those, then the 30-minute R4 soak (its RSS plot to runs/, not over docs/soak_rss.png).
SUITE_ENV := OMP_NUM_THREADS=1
acceptance: $(STAMP)
	$(SUITE_ENV) $(BIN)/python benchmarks/fuzz_service.py
	$(SUITE_ENV) $(BIN)/python benchmarks/overload_service.py --sensors 4,6 --duration 60
	$(SUITE_ENV) $(BIN)/python benchmarks/bench_service.py --checkpoint fsd/weights/cpu.pt --overhead-frames 30 \
	  --duration 10
soak: acceptance
	$(SUITE_ENV) $(BIN)/python benchmarks/soak_service.py --png runs/soak_rss.png

clean:
	rm -rf $(VENV) build *.egg-info
