"""Shipped scenario files (TOML): simulated participants and platforms, read with importlib.resources."""
