# The front door: `make run` and `make test` set everything up on a fresh machine
# (nothing but Python 3.11+ installed) and then do their job.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
JOB    ?= jobs/quickstart.toml
# workers for `make run`; the embedded cluster defaults to the number of cores
WORKERS ?=

.PHONY: run test bench lint clean setup setup-test

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

# stamps re-run the install whenever pyproject.toml changes
$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e .
	touch $@

$(VENV)/.installed-test: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@ $(VENV)/.installed

setup: $(VENV)/.installed
setup-test: $(VENV)/.installed-test

run: $(VENV)/.installed
	$(BIN)/bpicert run $(JOB) $(if $(WORKERS),--workers $(WORKERS))
	$(BIN)/bpicert report certificates/$(basename $(notdir $(JOB)))

test: $(VENV)/.installed-test
	$(BIN)/python -m pytest $(PYTEST_ARGS)

bench: $(VENV)/.installed-test
	$(BIN)/python -m benchmarks $(BENCH_ARGS)

lint: $(VENV)/.installed-test
	$(BIN)/ruff check shared services tests benchmarks

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache certificates
