# Quick start: `make train` (set up, run the main job) and `make test` (set up, run all tests).
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: setup train test lint clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	# the CPU build of torch first, so the project's range never pulls a CUDA build
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e ".[test]"
	touch $(STAMP)

setup: $(STAMP)

# The main job: PPO training with the default configuration (resumable: make train again
# continues it). `inhand train --help` lists every setting.
train: $(STAMP)
	if [ -f runs/train-default/config.json ]; then \
		$(VENV)/bin/inhand train --resume runs/train-default; \
	else \
		$(VENV)/bin/inhand train --run runs/train-default; \
	fi

# the suite on every core (pytest-xdist); `make test TEST_JOBS=0` runs it in one process
TEST_JOBS ?= auto
test: $(STAMP)
	$(PY) -m pytest -q -n $(TEST_JOBS)

lint: $(STAMP)
	$(VENV)/bin/ruff check . && $(VENV)/bin/ruff format --check .

clean:
	rm -rf $(VENV)
