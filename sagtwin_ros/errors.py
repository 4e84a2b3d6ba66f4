"""User-facing errors.

A :class:`SagtwinError` is a user mistake or bad input (malformed file, bad config, ...). The CLI
prints its message as one line, without a traceback, and exits with status 2.
"""


class SagtwinError(Exception):
    """A user-facing error whose message is a complete one-line diagnosis."""


def printable(text: object, limit: int = 80) -> str:
    """``text`` as it may appear inside a one-line message: every character that is not printable
    (line breaks, tabs, control and format characters) escaped as in ``repr``, and at most ``limit``
    characters (cut with ``...``). Use it for any text taken from a user's file."""
    s = str(text)
    if len(s) > limit:
        s = s[: max(limit - 3, 1)] + "..."
    if not s.isprintable():
        s = "".join(c if c.isprintable() else repr(c)[1:-1] for c in s)
    return s
