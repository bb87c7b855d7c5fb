# The two set-up commands are `make run` and `make test` (see README.md).
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
DATA    ?= recordings
# pytest workers (pytest-xdist); a test module stays on one worker, so its fixtures are built once
TEST_WORKERS ?= auto

.PHONY: run test lint typecheck imports pytest chromium clean-venv

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[dev,cluster]'
	touch $(STAMP)

# the studio answers at once and builds what is missing of the default library as jobs
run: $(STAMP)
	$(BIN)/liverscan serve --data $(DATA)

chromium:
	@command -v chromium >/dev/null 2>&1 || { \
	  echo "installing Debian's chromium for the browser tests"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null; }

lint: $(STAMP)
	$(BIN)/ruff check sim learner server tests
	$(BIN)/ruff format --check sim learner server tests

typecheck: $(STAMP)
	$(BIN)/mypy

imports: $(STAMP)
	$(BIN)/lint-imports

pytest: $(STAMP) chromium
	$(BIN)/python -m pytest -q -n $(TEST_WORKERS) --dist loadfile

test: lint typecheck imports pytest

clean-venv:
	rm -rf $(VENV)
