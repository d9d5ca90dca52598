"""Named exceptions whose messages say what was expected, what was found and how to fix it."""
from __future__ import annotations

import errno
from typing import Optional


class DdevalError(Exception):
    """Base class: the CLI prints the message on one line and exits with status 2."""

    exit_code = 2


class InputError(DdevalError):
    """A file, argument or value the user gave is not what ddeval expects."""

    def __init__(self, what: str, expected: str, found: str, fix: Optional[str] = None):
        message = f"{what}: expected {expected}, found {found}"
        if fix:
            message += f"; {fix}"
        super().__init__(message)
        self.what, self.expected, self.found, self.fix = what, expected, found, fix

    def __reduce__(self):  # so that it crosses process boundaries (worker pools) intact
        return type(self), (self.what, self.expected, self.found, self.fix)


class OutputExistsError(DdevalError):
    """Refusing to overwrite something the user already has."""

    def __init__(self, path: str):
        super().__init__(f"{path} already exists; pass --overwrite to replace it, or choose another output path")
        self.path = path

    def __reduce__(self):
        return type(self), (self.path,)


def one_line(text: str) -> str:
    """``text`` with its line breaks and runs of blanks folded into single spaces (CLI errors are one line)."""
    return " ".join(text.split())


#: errno -> (expected, found, fix) of an OSError on a path the user gave.
_OS_ERRORS = {
    errno.ENOENT: ("an existing file or folder", "nothing there", "check the path"),
    errno.EISDIR: ("a file", "a directory", "pass the path of a file, not of a folder"),
    errno.ENOTDIR: ("a folder (or a path through folders)", "a file in the way",
                    "pass a folder, or remove the file that stands where a folder is needed"),
    errno.EACCES: ("permission to read / write it", "permission denied", "fix the permissions or choose another path"),
    errno.EPERM: ("permission to read / write it", "operation not permitted", "choose another path"),
    errno.EEXIST: ("a path that does not exist yet", "an existing entry", "remove it or choose another path"),
    errno.ENOSPC: ("free disk space", "the disk full", "free some space or write elsewhere"),
    errno.EROFS: ("a writable file system", "a read-only one", "choose another output path"),
}


def os_error_message(exc: OSError) -> str:
    """One line for an OSError on a path: the path, what was expected there, what was found and how to fix it."""
    path = exc.filename if exc.filename2 is None else f"{exc.filename} -> {exc.filename2}"
    expected, found, fix = _OS_ERRORS.get(exc.errno, ("a usable path", exc.strerror or type(exc).__name__,
                                                      "check the path"))
    return f"{path}: expected {expected}, found {found}; {fix}"
