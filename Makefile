# The two commands for a fresh machine:  make demo   and   make test
#   make test       lint (ruff check, ruff format --check, mypy) and every test (CI runs this)
#   make test-fast  ruff and the tests that are neither slow nor browser tests (a minute or so)
#   make lint       ruff check, ruff format --check, mypy (tools/typecheck.py)
#   make format     apply ruff format and ruff's fixes
PY     := .venv/bin/python
STAMP  := .venv/.xpoint-installed
PYTEST ?= -q

.PHONY: demo test test-fast lint format bench clean setup

$(STAMP): pyproject.toml tools/setup.sh
	bash tools/setup.sh
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	bash examples/demo.sh

test: lint
	$(PY) -m pytest $(PYTEST)

test-fast: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) -m pytest $(PYTEST) -m "not slow and not browser"

lint: $(STAMP)
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) tools/typecheck.py

format: $(STAMP)
	$(PY) -m ruff format .
	$(PY) -m ruff check --fix .

bench: $(STAMP)
	$(PY) bench/bench_models.py

clean:
	rm -rf .venv .pytest_cache .ruff_cache build demo-out *.egg-info
