"""The platform firmware's C sources (docs/firmware.md), shipped as package data.

Not Python: the simulator (magrehab.drivers.sim.firmware_core) compiles ``core/`` and ``host/`` from here
into the shared library it runs, so the simulated platform's reflexes are the ones that ship on the Arduino.
"""
