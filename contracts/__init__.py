"""Contracts: what every layer above agrees on — messages, keys, config, units, device constants, errors, the bus and
the node runtime, and the session graph. Imports nothing else of magrehab."""
