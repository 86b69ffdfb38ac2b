# The two set-up commands of a fresh machine: `make up` (the main job) and `make test` (the tests).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

# The suite on two worker processes (pytest-xdist; tests/conftest.py says how it is spread), the 10
# slowest tests listed at the end.
TEST_WORKERS ?= 2
PYTEST := $(BIN)/pytest -n $(TEST_WORKERS) --dist loadgroup --no-loadscope-reorder --durations=10
# What another x86-64 CPU computes: torch's non-vectorised ATen kernels, oneDNN and MKL held to AVX2,
# numpy without its AVX-512 loops (on a machine without AVX-512 the last three change nothing).
OTHER_CPU := ATEN_CPU_CAPABILITY=default ONEDNN_MAX_CPU_ISA=AVX2 MKL_ENABLE_INSTRUCTIONS=AVX2 \
	NPY_DISABLE_CPU_FEATURES="AVX512F AVX512CD AVX512_SKX AVX512_CLX AVX512_CNL AVX512_ICL AVX512_SPR X86_V4"

.PHONY: up test test-fast test-other-cpu lint install clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

# ruff, then the layers (pyproject.toml, [tool.importlinter]): an upward import fails here
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/lint-imports --no-cache

test: lint
	$(PYTEST)

# the suite without the tests marked slow (training runs, service processes): a minute or two
test-fast: lint
	$(PYTEST) -m "not slow"

# the whole suite again on the kernels of another CPU (.ci/run runs it after `make test`), but the
# tests marked `learning`: whether a 20,000-step run takes off depends on every rounding on the way,
# as it depends on the seed (issue 18: learning that does not hang on either)
test-other-cpu: $(STAMP)
	$(OTHER_CPU) $(PYTEST) -m "not learning"

up: $(STAMP)
	$(BIN)/bicnet up --scenario 3m_vs_1sz --num-actors 2 --steps 40000 --eval-every 4000 --seed 1

clean:
	rm -rf $(VENV) build *.egg-info
