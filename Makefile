# Two entry points for a fresh machine: `make demo` (main job on the simulated default) and `make test`.
VENV  := .venv
PY    := $(VENV)/bin/python
STAMP := $(VENV)/.installed
WORKDIR ?= workdir/demo

.PHONY: setup demo test test-all rehearsal bench clean

$(STAMP): pyproject.toml constraints.txt scripts/setup.sh
	bash scripts/setup.sh

setup: $(STAMP)

demo: $(STAMP)
	$(PY) -m experiments.run --config=experiments/synthetic_urban_to_forest.py --workdir=$(WORKDIR)

# The paper's eight configs on simulated data in their datasets' own layouts (about 20 min).
rehearsal: $(STAMP)
	$(PY) -m experiments.rehearsal

test: $(STAMP)
	$(PY) -m pytest -q -m "not slow"

test-all: $(STAMP)
	$(PY) -m pytest -q

clean:
	rm -rf $(VENV) workdir .pytest_cache
