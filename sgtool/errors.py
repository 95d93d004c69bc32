"""User-facing errors: one sentence that says what is wrong and what to do.

The CLI maps every :class:`SgtoolError` to ``error: <message>`` on stderr and exit code 2.
"""


class SgtoolError(Exception):
    """Base class for errors caused by user input (files, options, recipes)."""

    exit_code = 2


class DataError(SgtoolError):
    """A dataset folder or file is missing, malformed or inconsistent."""


class ConfigError(SgtoolError):
    """A recipe, override or command-line option is invalid."""


class RunFolderError(SgtoolError):
    """A run folder is missing files or holds an unreadable checkpoint."""


class BatchFailedError(SgtoolError):
    """Some sequences of `sgtool batch` failed (the others finished); exit code 1."""

    exit_code = 1
