# Two commands do all set-up on a fresh machine:
#   make demo   -- create .venv, install, run the main job
#   make test   -- create .venv, install with the dev and cluster extras, run the test suite
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	# torch first, pinned: this takes the CPU wheel instead of a multi-GB CUDA build
	$(BIN)/pip install --quiet torch==2.13.0
	# the dev extra for the tests, the cluster extra (Ray) for the executor's test on a real Ray cluster
	$(BIN)/pip install --quiet -e '.[dev,cluster]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/python -m experiments.live --scenario scenarios/paper.toml

# three workers on two cores: the live tests' processes wait on each other part of the time
# (the suite measured 12.0 min with -n 3 against 14.7 with -n 2 on a quiet 2-core machine)
test: $(STAMP)
	OMP_NUM_THREADS=1 $(BIN)/python -m pytest -q -n 3 --dist worksteal tests

bench: $(STAMP)
	for f in bench/bench_*.py; do $(BIN)/python $$f || exit 1; done

clean:
	rm -rf $(VENV)
