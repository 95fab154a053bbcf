# The two quick-start commands: `make demo` and `make test`. Both set everything up first.
VENV ?= .venv
PY := $(VENV)/bin/python
export RERUN_TELEMETRY_ENABLED := false
export PYTHONUNBUFFERED := 1
export OMP_WAIT_POLICY := PASSIVE

.PHONY: setup demo test test-fast lint bench clean
setup:
	@bash scripts/setup.sh

demo: setup
	$(VENV)/bin/fm-viewer

lint: setup
	$(VENV)/bin/ruff check .

test: lint
	$(PY) -m pytest -q

# the unit tier: no slow, browser or real-KITTI tests
test-fast: setup
	$(PY) -m pytest -q -m "not slow and not browser and not kitti"

bench: setup
	$(VENV)/bin/fusionmapping bench

clean:
	rm -rf $(VENV) .pytest_cache
