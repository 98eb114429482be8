"""Errors meant for users: each says what was wrong and what was expected, in one line."""

import re

# What an upload's rows hold that a reason must never echo: coordinates and sensor
# readings (four or more decimals) and clock values (eight or more digits). The reasons'
# own numbers (counts, limits, "0.8-1.2 g") are shorter.
_CONTENT = re.compile(r"[-+]?\d*\.\d{4,}(?:[eE][-+]?\d+)?|[-+]?\d+\.\d+[eE][-+]?\d+|\d{8,}")


def printable(text: str) -> str:
    """``text`` with the lone surrogates of a name that is not UTF-8 spelled out
    (``\\udcff``): no terminal prints them and no Parquet string holds them."""
    return text.encode("utf-8", "backslashreplace").decode("utf-8")


def redact(message: str) -> str:
    """``message`` with every value that looks like upload content replaced by ``<value>``."""
    return _CONTENT.sub("<value>", message)


class DvseError(Exception):
    """Base class: the CLI prints these as one line, without a traceback."""

    exit_code = 1


class ConfigError(DvseError):
    """Invalid or unreadable settings."""

    exit_code = 2


class BadValue(DvseError):
    """A value the user gave (an option, a parameter, a name) that is not valid: the CLI
    exits 2, as for any bad option (README)."""

    exit_code = 2


class Rejected(DvseError):
    """An upload that cannot land: quarantined with a machine-readable ``code``.

    The message names the file inside the upload, the field and what was expected, and
    never a value of its rows: :func:`redact` takes out whatever a parser echoed.
    """

    def __init__(self, code: str, message: str) -> None:
        super().__init__(redact(message))
        self.code = code
