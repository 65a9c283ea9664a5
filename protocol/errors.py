"""Errors meant for the user as they stand, shared by every layer.

They live in the bottom layer so that each component's command line
(``tessellator.cli``, ``services.cli``, ``operator_client.cli``) can raise
:class:`UsageError` and ``mmt`` can catch every user error without any of them
importing upwards. ``mmt`` prints such an error as one line and exits with status 2.
"""

from __future__ import annotations


class UserError(ValueError):
    """An error whose message is meant for the user as it stands: one line naming the
    field or argument and the rule or limit. Base of :class:`UsageError`,
    :class:`protocol.ProtocolError` and :class:`tessellator.TessellationError`."""


class UsageError(UserError):
    """Bad command-line input; the message names the argument and the limit."""


#: What ``mmt`` reports as ``mmt COMMAND: error: MESSAGE`` with exit status 2.
USER_ERRORS: tuple[type[BaseException], ...] = (UserError,)


def user_errors() -> tuple[type[BaseException], ...]:
    """Exception types whose message is meant for the user as it stands (:data:`USER_ERRORS`)."""
    return USER_ERRORS
