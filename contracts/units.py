"""Device units → SI: the encoder's counts and the laser's millimetres as metres on the rail (docs/protocol.md).

``*_from`` take the platform's constants already read (``evaluate``'s per-sample loop reads them once)."""

from __future__ import annotations

from magrehab.contracts.config import PlatformParams


def laser_x2_m_from(laser_position_m: float, range_mm: int) -> float:
    """Top magnet position from a laser range: the sensor sits at ``laser.position_m`` looking along +x."""
    return laser_position_m + range_mm * 1e-3


def encoder_x1_m_from(m_per_count: float, counts: int) -> float:
    """Bottom magnet position at the centre of its encoder count (the count is a floor)."""
    return (counts + 0.5) * m_per_count


def laser_x2_m(params: PlatformParams, range_mm: int) -> float:
    return laser_x2_m_from(params.laser.position_m, range_mm)


def encoder_x1_m(params: PlatformParams, counts: int) -> float:
    return encoder_x1_m_from(params.encoder_m_per_count, counts)
