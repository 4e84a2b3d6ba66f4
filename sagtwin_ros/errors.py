"""User-facing errors.

A :class:`SagtwinError` is a user mistake or bad input (malformed file, bad config, ...). The CLI
prints its message as one line, without a traceback, and exits with status 2.
"""


class SagtwinError(Exception):
    """A user-facing error whose message is a complete one-line diagnosis."""
