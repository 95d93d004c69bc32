"""User-facing errors: one sentence that says what is wrong and what to do.

The CLI maps every :class:`SgtoolError` to ``error: <message>`` on stderr and exit code 2,
an :class:`OSError` to ``error: <path>: <reason>`` and exit code 2, and Ctrl-C
(:class:`KeyboardInterrupt` or :class:`Interrupted`) to one line and exit code 130.
"""

from __future__ import annotations

import errno
import os


class SgtoolError(Exception):
    """Base class for errors caused by user input (files, options, recipes)."""

    exit_code = 2


class DataError(SgtoolError):
    """A dataset folder or file is missing, malformed or inconsistent."""


class ConfigError(SgtoolError):
    """A recipe, override or command-line option is invalid."""


class RunFolderError(SgtoolError):
    """A run folder is missing files or holds an unreadable checkpoint."""


class OutputError(SgtoolError):
    """An output could not be written (read-only location, disk full, a file in the way)."""


class Interrupted(Exception):  # noqa: N818 - the user's word for it
    """Ctrl-C, with the one line to print (e.g. how to resume); the CLI exits 130.

    A plain Exception (not KeyboardInterrupt) so that typer passes it through untouched.
    """

    exit_code = 130

    def __init__(self, message: str = "interrupted") -> None:
        super().__init__(message)


def os_error_message(exc: OSError, path: str | os.PathLike | None = None) -> str:
    """One line for an OSError: ``path`` (the output the user named; else the error's own
    file name), the OS reason and a hint.

    >>> os_error_message(PermissionError(13, "Permission denied", "/ro/run"))
    '/ro/run: Permission denied; choose a writable location (e.g. --out elsewhere)'
    """
    where = path if path is not None else exc.filename
    reason = exc.strerror or str(exc) or type(exc).__name__
    hint = {
        errno.ENOSPC: "free some disk space or write elsewhere",
        errno.EDQUOT: "free some disk space or write elsewhere",
        errno.EACCES: "choose a writable location (e.g. --out elsewhere)",
        errno.EPERM: "choose a writable location (e.g. --out elsewhere)",
        errno.EROFS: "choose a writable location (e.g. --out elsewhere)",
        errno.ENOTDIR: "a file is in the way of a folder; choose another path",
        errno.EEXIST: "a file is in the way; remove it or choose another path",
        errno.EISDIR: "a folder is in the way of a file; choose another path",
    }.get(exc.errno or -1)
    head = f"{where}: {reason}" if where is not None else reason
    return f"{head}; {hint}" if hint else head


class BatchFailedError(SgtoolError):
    """Some sequences of `sgtool batch` failed (the others finished); exit code 1."""

    exit_code = 1
