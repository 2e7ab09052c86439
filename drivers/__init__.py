"""Talking to the device: the wire protocol and the serial driver core; the simulated platform in ``sim``."""
