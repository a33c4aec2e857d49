"""Units and clocks: metres, kPa gauge, integer nanoseconds since the epoch, monotonic for control."""

import time

MM_PER_M = 1000.0
KPA_PER_PSI = 6.894757
ATMOSPHERE_KPA = 101.325  # absolute pressure of one standard atmosphere; gauge pressure is relative to it


def m_to_mm(value_m):
    """Metres → millimetres (works on floats and numpy arrays)."""
    return value_m * MM_PER_M


def mm_to_m(value_mm):
    """Millimetres → metres (works on floats and numpy arrays)."""
    return value_mm / MM_PER_M


def now_ns() -> int:
    """Wall-clock time as integer nanoseconds since the epoch (for stamps that cross machines)."""
    return time.time_ns()


def monotonic_ns() -> int:
    """Monotonic time in nanoseconds (for control periods and timeouts; never jumps)."""
    return time.monotonic_ns()
