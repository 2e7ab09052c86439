# Two commands matter: `make run` and `make test`. Both create .venv on a fresh clone.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test soak lint bench clean sample-recording screenshot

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

# On an otherwise idle machine (docs/performance.md): the short soak (2 min, 200 Hz) and the chaos run (20 faults),
# then the long soak (30 min, 1 kHz).
soak: $(STAMP)
	$(BIN)/python -m pytest -q -s -p no:cacheprovider -m 'soak or not soak' tests/soak/test_soak.py tests/soak/test_chaos.py
	MAGREHAB_SOAK_S=1800 MAGREHAB_SOAK_RATE=1000 $(BIN)/python -m pytest -q -s -p no:cacheprovider tests/soak/test_soak.py

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/python benchmarks/run_all.py

# Regenerate the committed sample recording (recordings/sample-spasm-laser.rrd; docs/replay.md).
sample-recording: $(STAMP)
	$(BIN)/python scripts/make_sample_recording.py

# The web viewer 30 s into a live 200 Hz simulated session, in headless Chromium → viewer.png, annotated copy
# docs/viewer.png; fails unless the x1/x2/offset plots show >= 10 s of curve and the lag is <= 1 s (docs/viewer.md).
screenshot: $(STAMP)
	command -v chromium >/dev/null 2>&1 || (apt-get update && apt-get install -y chromium)
	$(BIN)/python scripts/screenshot_live_session.py --out viewer.png --annotate docs/viewer.png

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
