"""Device constants every layer shares: SAMPLE flag bits, EVENT codes, reject reasons, laser status, interrupters.

They are the firmware's (docs/protocol.md); the wire codec (``magrehab.drivers.protocol``) re-exports them, and the
safety core and the status panel read flags without depending on the codec.
"""

from __future__ import annotations

# SAMPLE.flags bits.
FLAG_MOTOR_ENABLED = 1 << 0
FLAG_END_STOP_LATCHED = 1 << 1
FLAG_TIMEOUT_STOP = 1 << 2
FLAG_COMMAND_CLAMPED = 1 << 3
FLAG_SIMULATED = 1 << 4

# EVENT.code values.
EVENT_HELLO = 1
"""Reserved: superseded by the HELLO packet (TYPE_HELLO); firmware does not send it."""
EVENT_END_STOP_HIT = 2
EVENT_TIMEOUT_STOP = 3
EVENT_RESET_DONE = 4
EVENT_COMMAND_REJECTED = 5

# EVENT_COMMAND_REJECTED arg0 reason codes.
REJECT_VELOCITY_NOT_FINITE = 1
REJECT_STOP_LATCHED = 2

# SAMPLE.laser_status: the VL53L0X RangeStatus; anything other than LASER_VALID is not a range.
LASER_VALID = 0
LASER_SIGMA_FAIL = 1
LASER_SIGNAL_FAIL = 2
LASER_MIN_RANGE_FAIL = 3
LASER_PHASE_FAIL = 4

# SAMPLE.interrupters: bit i = photo-interrupter i is blocked.
INTERRUPTER_COUNT = 5
INTERRUPTER_LOW_END = 0
INTERRUPTER_HIGH_END = 4
