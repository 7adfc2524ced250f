"""The error of a bad input. The command line exits with status 2 for it and with 1 for any other exception, which
is a fault of jaxquad's own."""

from __future__ import annotations


class JaxquadError(ValueError):
    """The base of every input error: the message names the value and the fix. It is a ValueError, so that
    `except ValueError` catches it too."""


class JaxquadWarning(UserWarning):
    """A warning of jaxquad's (an optional cache that cannot be used): the command line prints it as one line."""


def cut(value: object, limit: int = 80) -> str:
    """str(value), cut to about `limit` characters for a message (a 20,000-number --set is not echoed whole)."""
    text = str(value)
    return text if len(text) <= limit else f"{text[: limit - 30]}... ({len(text)} characters)"
