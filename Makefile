# One entry point for every routine task; .ci/run calls `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test test-unit bench lint clean

$(PY):
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip

# Reinstall only when the project's metadata changes (with the benchmarks' references: every bench
# section runs in a test at its tiny size); then compile the solver's kernels into
# numba's cache once (about a minute), so that no test or process start pays for it.
$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install -q -e '.[test,cluster,bench]'
	$(PY) -m ground.precompile
	touch $(STAMP)

# The head-on encounter over the real processes (router, sitl, fc, traffic), CMPC, end to end.
demo: $(STAMP)
	$(VENV)/bin/cmpc scenario run headon --mode sitl --out runs/demo

# The unit tests on both cores, then the integration tests (real processes and sockets, timed
# against the wall clock) one at a time; but the two-minute soak, which mostly waits on the clock,
# has the batch tests (CPU-bound, no timing asserted) run beside it, their output after its own.
test: test-unit
	@log=$$(mktemp); $(PY) -m pytest -q -m "integration and batch" -p no:cacheprovider >$$log 2>&1 & batch=$$!; \
	$(PY) -m pytest -q -m "integration and soak" -p no:cacheprovider; soak=$$?; \
	wait $$batch; beside=$$?; cat $$log; rm -f $$log; test $$soak -eq 0 -a $$beside -eq 0
	$(PY) -m pytest -q -m "integration and not soak and not batch" --durations=15

# The unit tests alone (no processes, sockets or browser), on both cores: about a minute and a half.
test-unit: $(STAMP)
	$(PY) -m pytest -q -m "not integration" -n 2

bench: $(STAMP)
	$(VENV)/bin/cmpc bench

lint: $(STAMP)
	$(VENV)/bin/ruff check .

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info
	find . -name __pycache__ -prune -exec rm -rf {} +
