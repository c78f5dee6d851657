"""User-facing errors: one clear line and a non-zero exit, never a traceback for a user mistake."""

from __future__ import annotations


class UserError(Exception):
    """A mistake in the user's input (bad path, bad config value, malformed data tree).

    The CLI catches it, prints ``error: <message>`` on one line to stderr and exits with ``exit_code``.
    """

    exit_code = 2

    def __init__(self, message: str, exit_code: int | None = None) -> None:
        super().__init__(message)
        if exit_code is not None:
            self.exit_code = exit_code


class ConfigError(UserError):
    """An unknown key, wrong type or out-of-range value in a config file or override."""


class DataError(UserError):
    """A data tree that does not follow the SoundSpaces 1.0 layout, or a reference into it that misses."""
