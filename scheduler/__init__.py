"""The trajectory scheduler core: a protocol file → velocity set-points in device time (no I/O, no clock)."""
