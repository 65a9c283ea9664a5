"""Errors the command line reports as one line with exit status 2 (never a traceback)."""

from __future__ import annotations

from protocol import ProtocolError


class UsageError(ValueError):
    """Bad command-line input; the message names the argument and the limit."""


def user_errors() -> tuple[type[BaseException], ...]:
    """Exception types whose message is meant for the user as it stands."""
    from tessellator.api import TessellationError

    return (UsageError, ProtocolError, TessellationError)
