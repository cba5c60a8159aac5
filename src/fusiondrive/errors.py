"""User-facing errors.

A ``UserError`` is a mistake the user can fix (a bad flag, a missing file, overlapping seeds).
The CLI prints its one-line message and exits with status 2, without a traceback; anything
else is a bug and keeps its traceback. Subclasses change the exit code:
``fusiondrive.fsio.WriteFailure`` (the file system refused a write) exits 1. ``Interrupted``
(Ctrl-C) prints what was kept and how to resume, and exits 130.
"""


class UserError(Exception):
    """A user mistake; the message says what is wrong and how to fix it, on one line."""

    exit_code = 2

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))


class Interrupted(Exception):
    """The user pressed Ctrl-C; the message says what was kept and how to resume. Exit 130."""

    exit_code = 130

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))
