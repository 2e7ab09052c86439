"""Talking to the device: the wire protocol, the serial driver node and the simulated platform."""
