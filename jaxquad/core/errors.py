"""The error of a bad input. The command line exits with status 2 for it and with 1 for any other exception, which
is a fault of jaxquad's own."""

from __future__ import annotations


class JaxquadError(ValueError):
    """The base of every input error: the message names the value and the fix. It is a ValueError, so that
    `except ValueError` catches it too."""
