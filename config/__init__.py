"""Data package shipped with magrehab: the platform parameter file (``platform.toml``)."""
