# rolls developer entry points. `make test` on a fresh clone does everything (setup included).
SHELL := /bin/bash
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.rolls-setup-stamp

.PHONY: setup test test-all test-train bench bench-all bench-adapters demo train-default eval-default benchmark-paper ablation transfer clean

setup: $(STAMP)

$(STAMP): requirements.txt setup.py setup.cfg package.xml
	@$(PYTHON) -c 'import sys; assert sys.version_info[:2] == (3, 11), f"rolls needs Python 3.11, found {sys.version.split()[0]} ($(PYTHON))"'
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip setuptools wheel
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	touch $(STAMP)

# The README's test command; .ci/run calls exactly this.
test: setup
	$(PY) -m pytest -q

test-all: setup
	$(PY) -m pytest -q -m "slow or not slow"

bench: setup
	$(VENV)/bin/rolls bench

bench-adapters: setup
	$(VENV)/bin/rolls bench --suite adapters

bench-all: setup
	$(VENV)/bin/rolls bench --suite all

test-train: setup
	$(PY) -m pytest -q test/test_train.py test/test_train_ddp.py

# The main job: simulated radar -> the real node over DDS -> PNGs + latency summary in demo_out/.
demo: setup
	$(PY) scripts/demo.py --out demo_out

# The bundled default model (rolls_core/weights/default.pt), from simulator bags; ~1.5 h on 2 cores.
train-default: setup
	$(PY) scripts/train_default.py

# The bundled model's held-out navigation table (15 worlds, three radar presets, three densities; ~30 min).
eval-default: setup
	$(PY) scripts/eval_default.py

# The paper's table on the standard simulated benchmark (see README: run time).
benchmark-paper: setup
	$(PY) scripts/benchmark_paper.py

# Downstream tasks: pre-trained vs scratch fine-tuning on the downstream tasks, 5 seeds, two head
# variants (~40 min on 2 cores from nothing; simulates missing bags into runs/default/bags); see
# docs/readme/downstream.md.
# Stage 1's supervision, four ways at one budget (needs make train-default's cache, make eval-default's bags).
ablation: setup
	$(PY) scripts/ablation_supervision.py --cache runs/default/cache/train_sim --bags runs/heldout3 --bag-glob '*_30[0-8]'

transfer: setup
	$(PY) scripts/downstream_transfer.py

clean:
	rm -rf $(VENV) build install log *.egg-info demo_out
