# The two commands of the README. Both create .venv from environment.lock when it is missing
# or older than the lock (and only then), then run.
PYTHON ?= python3.11
VENV := .venv
STAMP := $(VENV)/.installed
SCALE ?= paper
SEED ?= 42

.PHONY: test reproduce benchmark

$(STAMP): environment.lock
	rm -rf $(VENV)
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet -r environment.lock
	$(VENV)/bin/python -m pip install --quiet --no-deps -e .
	touch $(STAMP)

# Two pytest-xdist workers on the 2 cores, one thread each (the longest test starts first).
test: $(STAMP)
	OMP_NUM_THREADS=1 $(VENV)/bin/python -m pytest -n auto --dist worksteal

# Every table and figure: the notebooks run with papermill (see README). Default: the paper-scale
# evaluation from the committed checkpoints; FROM_SCRATCH=1 also generates the training data and
# trains both models; SWEEP=1 reruns the sweeps behind notebooks 05 and 06 (about an hour);
# SCALE=ci runs everything from scratch at the small scale.
reproduce: $(STAMP)
	$(VENV)/bin/inttrajsim reproduce --scale $(SCALE) --seed $(SEED) $(if $(FROM_SCRATCH),--from-scratch) $(if $(SWEEP),--sweep)

benchmark: $(STAMP)
	$(VENV)/bin/python benchmarks/generate.py --train
	$(VENV)/bin/python benchmarks/metrics.py
	$(VENV)/bin/python benchmarks/train.py
	$(VENV)/bin/python benchmarks/closed_loop.py --driver inttrajsim
