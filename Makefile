# `make test` and `make demo` create .venv when it is missing and install the project into it.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: test test-fast lint demo install bench clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test]"
	touch $(STAMP)

install: $(STAMP)

# everything: unit, doctests, learning checks, recipe/grid subprocesses, the README example (CI)
test: $(STAMP)
	$(PY) -m pytest -q --doctest-modules torchrl_hcg tests

# the dev loop: the same without the tests marked @pytest.mark.slow (<= 3 min on 2 cores)
test-fast: $(STAMP)
	$(PY) -m pytest -q --doctest-modules torchrl_hcg tests -m "not slow"

# ruff with the rules in pyproject.toml (CI runs it after the tests)
lint: $(STAMP)
	$(VENV)/bin/ruff check torchrl_hcg recipes tests benchmarks

# A few minutes of DDPG+HER on FetchReach-v4 (reaches ~1.0 success within its first epoch).
demo: $(STAMP)
	$(PY) recipes/ddpg_hcg.py env.name=FetchReach-v4 trainer.epochs=3 logger.run_dir=runs/demo/FetchReach-v4

bench: $(STAMP)
	$(PY) -m pip install --quiet -e ".[bench]"
	$(PY) benchmarks/throughput.py

clean:
	rm -rf runs outputs multirun wandb
