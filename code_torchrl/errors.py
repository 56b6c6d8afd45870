"""The one-line configuration error every check of a run's settings raises."""
from __future__ import annotations

from typing import Any


class ConfigError(ValueError):
    """A configuration value outside what is allowed (reported in one line)."""


def check(ok: bool, key: str, value: Any, allowed: str) -> None:
    """Raise ``ConfigError("<key>=<value> is invalid; allowed: <allowed>")`` unless ``ok``."""
    if not ok:
        raise ConfigError(f"{key}={value!r} is invalid; allowed: {allowed}")
