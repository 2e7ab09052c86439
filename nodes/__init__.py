"""Nodes: thin shells that put a core on the bus (decode, call the core, encode)."""
