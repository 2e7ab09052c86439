# Two commands matter: `make run` and `make test`. Both create .venv on a fresh clone.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test soak lint bench clean sample-recording

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

# A simulated session: every node as its own process, live status; Ctrl-C stops the motor, then the nodes.
# (`magrehab demo` is still there: the simulator driven directly over its serial port, no bus.)
run: $(STAMP)
	$(BIN)/magrehab session start --sim --protocol protocols/paper-15rpm.toml

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q

# Whole-session soak and chaos (docs/performance.md): minutes each, on an otherwise idle machine.
soak: $(STAMP)
	$(BIN)/python -m pytest -q -s -m soak

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/python benchmarks/run_all.py

# Regenerate the committed sample recording (recordings/sample-spasm-laser.rrd; docs/replay.md).
sample-recording: $(STAMP)
	$(BIN)/python scripts/make_sample_recording.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
