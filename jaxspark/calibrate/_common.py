"""Shared by the calibration modules (internal): the house error message as a ConfigError.
"""

from __future__ import annotations

from typing import Any

from ..validate import ConfigError

__all__ = ["err"]


def err(name: str, value: Any, expected: str) -> ValueError:
    """ConfigError("{name}: got {value!r}; expected {expected}")."""
    return ConfigError(f"{name}: got {value!r}; expected {expected}")
