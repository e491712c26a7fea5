# Entry points for a new user; each creates the environment if it is missing.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: venv demo demo-quick demo-scratch test lint clean-demo

$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]' -c constraints.txt
	touch $(STAMP)

## venv: create .venv with adafuse and the tested versions of its dependencies (constraints.txt)
venv: $(STAMP)

## demo: dataset, stage 2 on the shipped experts, every method evaluated, report into demo/
demo: $(STAMP)
	$(BIN)/adafuse demo --out demo

## demo-quick: the same at a smaller size into demo-quick/
demo-quick: $(STAMP)
	$(BIN)/adafuse demo --quick

## demo-scratch: every expert and fusion trained from scratch (short schedules) into demo-scratch/
demo-scratch: $(STAMP)
	$(BIN)/adafuse demo --from-scratch

## test: run the test suite (and ruff)
test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/pytest

clean-demo:
	rm -rf demo demo-quick demo-scratch demo-scratch-quick
