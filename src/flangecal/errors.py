"""One exception family for every failure a user can cause or fix.

The CLI turns a :class:`FlangecalError` into one sentence on stderr and a non-zero exit status;
any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations


class FlangecalError(Exception):
    """Base class: a known failure, reported to the user as one clear sentence."""

    exit_code = 2


class InputError(FlangecalError, ValueError):
    """A file, field or argument is missing or malformed (names the file, field and expectation)."""

    exit_code = 2


class DetectionError(FlangecalError):
    """The flange (or part of it) could not be found in an image."""

    exit_code = 3


class DegenerateError(FlangecalError, ValueError):
    """The data cannot determine the requested quantity (too little or degenerate motion, ...)."""

    exit_code = 4


class InconsistentDataError(FlangecalError):
    """The inputs contradict each other far beyond their noise (e.g. a mistyped robot reading):
    any result would be wrong, so none is returned unless the user insists."""

    exit_code = 5


class FileSystemError(FlangecalError):
    """The file system refused a read or a write (permission denied, disk full, file too large,
    read-only file system, ...): the environment's problem, not the data's nor flangecal's."""

    exit_code = 74  # BSD sysexits EX_IOERR


def file_system_error(exc: OSError, action: str, path) -> FileSystemError:
    """``exc`` as one sentence: "cannot write '/path/x': File too large." (``action`` a verb
    phrase such as "write" or "create the folder")."""
    return FileSystemError(f"cannot {action} '{path}': {exc.strerror or exc}.")
