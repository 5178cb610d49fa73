# MPC Lab: `make run` serves the dashboard, `make test` runs every test.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: run test lint typecheck bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev,bench,ray]'
	touch $(STAMP)

run: $(STAMP)
	@echo "MPC Lab dashboard: http://127.0.0.1:8000"
	$(VENV)/bin/mpclab serve --host 127.0.0.1 --port 8000

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(MAKE) --no-print-directory typecheck

# mypy over mpclab.core through a link tree (see [tool.mypy] in pyproject.toml)
typecheck: $(STAMP)
	mkdir -p build/typecheck/mpclab
	ln -sfn ../../../core build/typecheck/mpclab/core
	$(VENV)/bin/mypy

test: lint
	$(PY) -m pytest -q

bench: $(STAMP)
	$(VENV)/bin/mpclab bench

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info
