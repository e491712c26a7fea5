# Two entry points for a new user; each creates the environment if it is missing.
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test lint clean-demo

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

## demo: build the default InOutDoor-Sim dataset into demo/ and write its contact sheet
demo: $(STAMP)
	$(BIN)/adafuse synth --out demo/inoutdoor-sim --preset default --overwrite

## test: run the test suite (and ruff)
test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/pytest

clean-demo:
	rm -rf demo
