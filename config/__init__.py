"""The platform parameter file (``platform.toml``), shipped as package data."""
