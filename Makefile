# Two commands matter: `make run` and `make test`. Both create .venv on a fresh clone.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test soak lint bench clean sample-recording screenshot firmware firmware-toolchain

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[test]'
	# compile the EKF's numba kernels into their cache once (7 CPU-s), not inside a first session's start-up
	$(BIN)/python -c "from magrehab.estimation import jit; jit.kernels()"
	# byte-compile magrehab's own modules once: with PYTHONDONTWRITEBYTECODE set (as here) every command would
	# compile them from source at start-up (~0.06 s of a replay); a changed file is still recompiled in memory
	$(BIN)/python -m compileall -q app contracts drivers estimation nodes scheduler supervisor viz config > /dev/null
	touch $(STAMP)

# A simulated session: the composed control loop, viz and the simulator; live status; Ctrl-C stops the motor first.
# (`magrehab demo` is still there: the simulator driven directly over its serial port, no bus.)
run: $(STAMP)
	$(BIN)/magrehab session start --sim --protocol protocols/paper-15rpm.toml

# The suite runs the firmware's simavr round trip too, so it builds the firmware first (toolchain via apt-get).
test: $(STAMP) firmware
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q --durations=15

# On an otherwise idle machine (docs/performance.md): the short soak (2 min, 200 Hz) and the chaos run (20 faults),
# then the long soak (30 min, 1 kHz).
soak: $(STAMP)
	$(BIN)/python -m pytest -q -s -p no:cacheprovider -m 'soak or not soak' tests/soak/test_soak.py tests/soak/test_chaos.py
	MAGREHAB_SOAK_S=1800 MAGREHAB_SOAK_RATE=1000 $(BIN)/python -m pytest -q -s -p no:cacheprovider tests/soak/test_soak.py

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP) firmware
	$(BIN)/python benchmarks/run_all.py

# The Arduino Mega firmware (docs/firmware.md): installs Debian's AVR toolchain and simavr when missing
# (apt-get, as root), then builds firmware/build/magrehab.hex and the simavr harness.
firmware-toolchain:
	@command -v avr-gcc >/dev/null && test -f /usr/include/simavr/sim_avr.h || \
		(apt-get update && apt-get install -y gcc-avr avr-libc binutils-avr simavr libsimavr-dev libsimavrparts1)

firmware: firmware-toolchain
	$(MAKE) -C firmware all sim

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
