# The front door: `make run` and `make test` set everything up on a fresh machine
# (nothing but Python 3.11+ installed) and then do their job.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
JOB    ?= jobs/quickstart.toml
# workers for `make run`; the embedded cluster defaults to the number of cores
WORKERS ?=

.PHONY: run test bench lint clean setup setup-test chromium bytecode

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

# The package's bytecode, as a regular install has it. An editable install writes none
# where PYTHONDONTWRITEBYTECODE is set (CI machines, containers), and then every process
# compiled the sources it imports, every time: each daemon of `bpicert run` 0.1-0.2 s of
# CPU. Only the files changed since are compiled again.
bytecode: | $(BIN)/python
	$(BIN)/python -m compileall -q -j 0 shared services benchmarks

# The browser tests drive Debian's Chromium through Playwright (which cannot download a
# browser here). Installed when missing and we can (root with apt, as CI is); otherwise
# say how. The tests themselves fail, never skip, without it. BPICERT_CHROMIUM overrides.
CHROMIUM ?= $(or $(BPICERT_CHROMIUM),/usr/bin/chromium)
chromium:
	@if [ -x "$(CHROMIUM)" ]; then :; \
	elif [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
		echo "installing Debian's chromium for the browser tests"; \
		export DEBIAN_FRONTEND=noninteractive; \
		apt-get install -y -q chromium >/dev/null 2>&1 || \
		{ apt-get update -q >/dev/null && apt-get install -y -q chromium >/dev/null; } || \
		echo "warning: could not install chromium; the browser tests will fail"; \
	else \
		echo "warning: no $(CHROMIUM): the browser tests need it (sudo apt-get install -y chromium, or set BPICERT_CHROMIUM)"; \
	fi

run: $(VENV)/.installed bytecode
	$(BIN)/bpicert run $(JOB) $(if $(WORKERS),--workers $(WORKERS))
	$(BIN)/bpicert report certificates/$(basename $(notdir $(JOB)))

# test files spread over TEST_WORKERS processes (pytest-xdist; 1 runs them in this one)
TEST_WORKERS ?= 2
test: $(VENV)/.installed-test chromium bytecode
	$(BIN)/python -m pytest $(if $(filter 1,$(TEST_WORKERS)),,-n $(TEST_WORKERS) --dist loadfile) $(PYTEST_ARGS)

bench: $(VENV)/.installed-test bytecode
	$(BIN)/python -m benchmarks $(BENCH_ARGS)

lint: $(VENV)/.installed-test
	$(BIN)/ruff check shared services tests benchmarks

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache certificates
	find shared services benchmarks tests -name __pycache__ -prune -exec rm -rf {} +
