# The two commands of the README: `make run` (set up + main job), `make test` (set up + tests).
# Both create or reuse the virtual environment in .venv and install what they need.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-dev

.PHONY: setup run test bench bundle clean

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

bench: $(STAMP)
	$(PY) -m bench.bench_detnet

# The shipped bundle: the pre-trained light DetNet on the STB pair (rectified, R = identity).
bundle: $(STAMP)
	$(PY) -m adapter export --checkpoint models/pretrained/detnet_light.pt --layout stb \
		--rotation identity --intrinsics stb --out models/bundles --force --default

clean:
	rm -rf $(VENV) .pytest_cache
