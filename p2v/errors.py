"""The project's one error type.

Every problem caused by the user's input (a missing file, a corrupt image, a malformed
metadata line, an impossible camera) is raised as :class:`P2VError` with a message that
names the file and the problem. The command line prints that message on one line and
exits non-zero; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import os


class P2VError(Exception):
    """A user-facing error: one line, naming the offending file where there is one."""

    def __init__(self, message: str, path: str | os.PathLike | None = None):
        self.path = None if path is None else os.fspath(path)
        super().__init__(f"{self.path}: {message}" if self.path else message)


def user_message(error: BaseException) -> str:
    """The one line to show a user for ``error``.

    An exception raised in a DataLoader worker reaches the main process re-raised by torch
    with the worker's whole traceback as its message ("Caught P2VError in DataLoader worker
    process 0. Original Traceback ... p2v.errors.P2VError: FILE: problem"); the message is
    then its last line, less the exception's type.
    """
    text = str(error)
    if text.startswith("Caught ") and "\nOriginal Traceback" in text:
        last = text.rstrip().splitlines()[-1]
        kind, sep, rest = last.partition(": ")
        text = rest if sep and " " not in kind else last
    return text
