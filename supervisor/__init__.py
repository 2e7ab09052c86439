"""The safety supervisor core: state machine, detachment watchdog, recovery, command arbitration."""
