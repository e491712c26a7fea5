# Entry points for a new user; each creates the environment if it is missing.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: venv demo demo-quick test lint clean-demo

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]' -c constraints.txt
	touch $(STAMP)

## venv: create .venv with adafuse and the tested versions of its dependencies (constraints.txt)
venv: $(STAMP)

## demo: dataset, every expert and fusion, evaluation and report into demo/ (~7 min, 2 cores)
demo: $(STAMP)
	$(BIN)/adafuse demo --out demo

## demo-quick: the same at a smaller size into demo-quick/ (~3 min)
demo-quick: $(STAMP)
	$(BIN)/adafuse demo --quick

## test: run the test suite (and ruff)
test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/pytest

clean-demo:
	rm -rf demo demo-quick
