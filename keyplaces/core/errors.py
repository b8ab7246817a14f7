"""The error family for mistakes a user can make and fix.

Every message names the file, frame, key or value at fault and says what was expected. The CLI
prints one line and exits with status 2; so it does for an operating-system error about a named
file (`os_error_message`). Anything else that escapes is an internal bug.
"""

import errno


class KeyplacesError(Exception):
    """Base of every user-facing error."""


class DatasetError(KeyplacesError):
    """A sequence cannot be found, detected or read."""


class CalibrationError(KeyplacesError):
    """A calibration file or value is missing or malformed."""


class ConfigError(KeyplacesError):
    """A configuration file or key is invalid."""


class StateFileError(KeyplacesError):
    """A saved map or checkpoint is truncated, foreign or from a newer version."""


_OS_ERROR_HINTS = {
    errno.EACCES: "check its permissions and those of the folder it is in",
    errno.EPERM: "check its permissions and those of the folder it is in",
    errno.EROFS: "the file system is read-only; choose a place you can write to",
    errno.EEXIST: "a file stands where a folder is needed; remove it or choose another path",
    errno.ENOTDIR: "part of the path is a file, not a folder; choose another path",
    errno.EISDIR: "expected a file",
    errno.ENOENT: "check the path",
    errno.ENOSPC: "the disk is full; free some space or write elsewhere",
    errno.EDQUOT: "the disk quota is used up; free some space or write elsewhere",
}


def os_error_message(exc: OSError) -> str | None:
    """One line for an operating-system error about a named file: the path, what went wrong, what
    to do. None when the error names no file (then it is not the user's to fix: let it raise)."""
    # a rename (an atomic write's last step) names its source and destination: the destination is the user's
    path = exc.filename2 if exc.filename2 is not None else exc.filename
    if path is None:
        return None
    what = (exc.strerror or exc.__class__.__name__).lower()
    hint = _OS_ERROR_HINTS.get(exc.errno)
    return f"{path}: {what}" + (f"; {hint}" if hint else "")
