"""Errors meant for users: each says what was wrong and what was expected, in one line."""


class DvseError(Exception):
    """Base class: the CLI prints these as one line, without a traceback."""

    exit_code = 1


class ConfigError(DvseError):
    """Invalid or unreadable settings."""

    exit_code = 2


class Rejected(DvseError):
    """An upload that cannot land: quarantined with a machine-readable ``code``.

    The message names the file inside the upload, the field and what was expected.
    """

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
