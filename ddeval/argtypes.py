"""Argument types and path checks of the command line: bad values are one line with exit status 2, found up front."""
from __future__ import annotations

import argparse
import math
import os
from typing import Optional

from ddeval.errors import InputError, OutputExistsError


def positive_int(text: str) -> int:
    """An integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


def integer(text: str) -> int:
    """Any integer."""
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None


def non_negative_int(text: str) -> int:
    """An integer >= 0."""
    value = integer(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {value}")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text}")
    return value


# ------------------------------------------------------------------------------------------------ path checks
def _blocking_ancestor(path: str) -> Optional[str]:
    """The nearest existing ancestor of ``path`` when it is not a folder (a file where a folder must be made)."""
    parent = os.path.dirname(os.path.abspath(path))
    while parent and not os.path.exists(parent):
        parent = os.path.dirname(parent)
    return parent if parent and not os.path.isdir(parent) else None


def check_output_folder(path: str, option: str) -> None:
    """``path`` is a folder or can be created as one."""
    blocker = path if os.path.exists(path) and not os.path.isdir(path) else _blocking_ancestor(path)
    if blocker:
        raise InputError(f"{option} {path}", "a folder (or a path where one can be created)",
                         f"a file at {blocker}", f"choose another {option}")


def check_output_file(path: str, option: str, overwrite: bool) -> None:
    """``path`` can be written as a file: not a folder, not existing unless ``overwrite``, no file in its way."""
    if os.path.isdir(path):
        raise InputError(f"{option} {path}", "a file path", "a directory", f"pass a file name, e.g. {option} "
                         f"{os.path.join(path, 'predictions.json')}")
    blocker = _blocking_ancestor(path)
    if blocker:
        raise InputError(f"{option} {path}", "a path inside a folder", f"a file at {blocker}",
                         f"choose another {option}")
    if os.path.exists(path) and not overwrite:
        raise OutputExistsError(path)


def check_input_file(path: str, option: str, fix: str) -> None:
    """``path`` is an existing file."""
    if not os.path.isfile(path):
        found = "a directory" if os.path.isdir(path) else "nothing there"
        raise InputError(f"{option} {path}", "an existing file", found, fix)


def check_input_folder(path: str, option: str, fix: str) -> None:
    """``path`` is an existing folder."""
    if not os.path.isdir(path):
        found = "a file" if os.path.exists(path) else "nothing there"
        raise InputError(f"{option} {path}", "an existing folder", found, fix)
