# The two commands of the README. Both create .venv from environment.lock when it is missing
# (and only then), then run.
PYTHON ?= python3.11
VENV := .venv
STAMP := $(VENV)/.installed
SCALE ?= paper
SEED ?= 42

.PHONY: test reproduce benchmark

$(STAMP):
	rm -rf $(VENV)
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet -r environment.lock
	$(VENV)/bin/python -m pip install --quiet --no-deps -e .
	touch $(STAMP)

test: $(STAMP)
	$(VENV)/bin/python -m pytest

# The pipeline as far as it exists: the ground-truth recordings of the chosen scale, the
# metrics of the evaluation recording (our Table III) and the TTC cross-check with SUMO's SSM.
reproduce: $(STAMP)
	$(VENV)/bin/inttrajsim generate --scale $(SCALE) --seed $(SEED) --out data/$(SCALE)
	$(VENV)/bin/inttrajsim evaluate data/$(SCALE)/eval --out results/$(SCALE)/ground_truth
	$(VENV)/bin/inttrajsim evaluate data/$(SCALE)/train --out results/$(SCALE)/ground_truth_train
	$(VENV)/bin/inttrajsim ssm-check data/$(SCALE)/eval --out results/$(SCALE)/ground_truth --quiet

benchmark: $(STAMP)
	$(VENV)/bin/python benchmarks/generate.py --train
	$(VENV)/bin/python benchmarks/metrics.py
