# Two entry points (see README): `make run` (main job on the embedded default) and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DATA ?= data/tiny
RUN ?= runs/quickstart

.PHONY: install run test test-fast bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch pinned to the CPU build first so nothing later pulls a CUDA build
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

# Main job on the embedded default: tiny procedural data (resumable: skipped once complete), a short training
# run, and the evaluation table (clean and attacked) printed at the end.
STEPS ?= 3000
run: $(STAMP)
	$(BIN)/saavn data make --preset tiny --out $(DATA)
	$(BIN)/saavn train --local --preset tiny --variant saavn:PVC --steps $(STEPS) --data-root $(DATA) --out $(RUN)

test: $(STAMP)
	$(BIN)/python -m pytest -n 2 -q -m "not slow" tests

test-all: $(STAMP)
	$(BIN)/python -m pytest -n 2 -q tests

clean:
	rm -rf $(VENV) data runs
