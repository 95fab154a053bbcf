# The two quick-start commands: `make demo` and `make test`. Both set everything up first.
VENV ?= .venv
PY := $(VENV)/bin/python
export RERUN_TELEMETRY_ENABLED := false
export PYTHONUNBUFFERED := 1
export OMP_WAIT_POLICY := PASSIVE

.PHONY: setup demo test bench clean
setup:
	@bash scripts/setup.sh

demo: setup
	$(VENV)/bin/fm-viewer

test: setup
	$(PY) -m pytest -q

bench: setup
	$(VENV)/bin/fusionmapping bench

clean:
	rm -rf $(VENV) .pytest_cache
