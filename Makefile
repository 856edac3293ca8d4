# Two commands do all the set-up on a fresh machine:
#   make demo   - virtual environment, the package, and the main job on the sample pair
#   make test   - the test extras and the whole test suite
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
OUT ?= demo-output

.PHONY: demo test install install-test lint benchmarks clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(VENV)/.installed: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e .
	touch $@

$(VENV)/.installed-test: pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e ".[test]"
	touch $@ $(VENV)/.installed

install: $(VENV)/.installed

install-test: $(VENV)/.installed-test

demo: install
	$(BIN)/xrayriblungrecon demo --out $(OUT)
	@echo "open $(OUT)/report.html"

test: install-test
	$(BIN)/python -m pytest

lint: install-test
	$(BIN)/python -m pip install --quiet ruff
	$(BIN)/ruff check .

benchmarks: install-test
	for script in Testing/benchmarks/benchmark_*.py; do $(BIN)/python $$script || exit 1; done

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache
