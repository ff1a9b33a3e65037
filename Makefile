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

# Every benchmark at its smallest sizes (`--smoke`: checks that they run, measures nothing), then
# benchmarks/RESULTS.md from the recorded tables. Measuring: python -m benchmarks.<topic> ... --write.
bench: $(STAMP)
	$(PY) -m pytest -q -m slow tests/test_benchmark_smoke.py
	$(PY) -m benchmarks.assemble_results

clean:
	rm -rf $(VENV) workdir .pytest_cache
