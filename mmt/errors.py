"""Re-export: the user errors live in the bottom layer, :mod:`protocol.errors`.

Kept so that ``from mmt.errors import UsageError`` (the benchmarks) keeps
working; new code imports :mod:`protocol.errors`, which every layer may use.
"""

from protocol.errors import USER_ERRORS, UsageError, UserError, user_errors

__all__ = ["USER_ERRORS", "UsageError", "UserError", "user_errors"]
