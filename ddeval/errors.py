"""Named exceptions whose messages say what was expected, what was found and how to fix it."""
from __future__ import annotations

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


class OutputExistsError(DdevalError):
    """Refusing to overwrite something the user already has."""

    def __init__(self, path: str):
        super().__init__(f"{path} already exists; pass --overwrite to replace it, or choose another output path")
        self.path = path
