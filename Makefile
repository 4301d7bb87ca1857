# Two commands set everything up and run: `make demo` (the main job on sample_data/) and `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python
ICI := $(VENV)/bin/ici

.PHONY: setup demo test test-fast sample-data benchmarks clean

setup:
	@bash scripts/setup.sh

demo: setup
	bash scripts/demo.sh

test: setup
	$(PY) -m pytest -q

test-fast: setup
	$(PY) -m pytest -q -m "not slow"

sample-data: setup
	bash scripts/make_sample_data.sh

benchmarks: setup
	$(PY) benchmarks/run_all.py

clean:
	rm -rf $(VENV) .pytest_cache build *.egg-info
