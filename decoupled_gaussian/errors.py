"""The one error type for user mistakes.

Anything a user can cause (a bad file, a missing field, a wrong flag) raises
:class:`UserError` with a one-line message naming the file, field or flag; the
CLI prints it and exits with code 2 instead of a traceback. Everything else is
a bug and keeps its traceback.
"""


class UserError(Exception):
    """A problem with the user's input, reported as one line, exit code 2."""
