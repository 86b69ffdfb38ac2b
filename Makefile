# The two set-up commands of a fresh machine: `make up` (the main job) and `make test` (the tests).
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: up test lint install clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip

$(STAMP): $(BIN)/python pyproject.toml
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

lint: $(STAMP)
	$(BIN)/ruff check .

test: lint
	$(BIN)/pytest

up: $(STAMP)
	$(BIN)/bicnet up --scenario 3m_vs_1sz --num-actors 2 --steps 40000 --eval-every 4000 --seed 1

clean:
	rm -rf $(VENV) build *.egg-info
