"""Errors meant for users: each says what was wrong and what was expected, in one line."""


class DvseError(Exception):
    """Base class: the CLI prints these as one line, without a traceback."""

    exit_code = 1


class ConfigError(DvseError):
    """Invalid or unreadable settings."""

    exit_code = 2
