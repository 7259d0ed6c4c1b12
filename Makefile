# The two commands of the README: `make run` (set up + main job), `make test` (set up + tests).
# Both create or reuse the virtual environment in .venv and install what they need.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-dev

.PHONY: setup run test test-quick bench bench-all clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

run: $(STAMP)
	$(PY) -m adapter demo

test: $(STAMP)
	$(PY) -m pytest -q

# The inner loop: everything but the tests marked slow.
test-quick: $(STAMP)
	$(PY) -m pytest -q -m 'not slow'

# lists every benchmark and how to start it (python -m bench.NAME); `make bench-all` runs those
# that need nothing but the repository
bench: $(STAMP)
	$(PY) -m bench

bench-all: $(STAMP)
	$(PY) -m bench all

clean:
	rm -rf $(VENV) .pytest_cache
