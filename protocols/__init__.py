"""Shipped protocol files (TOML): the operator's trajectories, read with importlib.resources."""
