# The two commands of the README: `make run` (set up + main job), `make test` (set up + tests).
# Both create or reuse the virtual environment in .venv and install what they need.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-dev

.PHONY: setup run lint test test-quick bench bench-all bundle clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[dev,ray]'
	touch $(STAMP)

setup: $(STAMP)

# The service on the shipped bundle (a fresh data dir is seeded with it); uvicorn serves until Ctrl-C.
run: $(STAMP)
	@echo "S2DHand service: http://$${S2DHAND_HOST:-127.0.0.1}:$${S2DHAND_PORT:-8000} (API docs at /docs)"
	S2DHAND_DATA_DIR=$${S2DHAND_DATA_DIR:-data/service} $(PY) -m service

# ruff (rules and their exceptions in pyproject.toml) over the product and the tests, then pylint's
# duplicate-code check (six or more similar lines between two modules) over the product.
PRODUCT := handpose adapter service clients jobstore bench diagnostics
LINTED := $(PRODUCT) tests

lint: $(STAMP)
	$(VENV)/bin/ruff check $(LINTED)
	$(VENV)/bin/pylint $(PRODUCT)

test: lint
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

# The shipped bundle: the default light DetNet (distilled on real crops) on the STB pair (rectified, R = identity);
# its hand-presence rule measured on every frame of the real capture where ../shared has it (docs/bundles.md).
bundle: $(STAMP)
	$(PY) -m adapter export --checkpoint models/pretrained/detnet_light_real.pt --layout stb \
		--rotation identity --intrinsics stb --presence-every 1 --out models/bundles --force --default

clean:
	rm -rf $(VENV) .pytest_cache
