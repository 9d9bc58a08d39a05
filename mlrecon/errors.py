"""The user-facing error: one clear sentence, a non-zero exit, never a traceback."""


class UserError(Exception):
    """Bad input from the user (a file, field, channel or option). ``str(err)`` is the one sentence shown."""

    exit_code = 2


class OptionError(UserError, ValueError):
    """A bad ``-o KEY=VALUE`` option of a bench (also a ValueError, for callers that call a bench's ``run``
    directly)."""
