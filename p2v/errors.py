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
