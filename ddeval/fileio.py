"""Atomic file writes: a temporary file next to the target, fsync, then os.replace (no half-written outputs)."""
from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable, Union

from ddeval.errors import OutputExistsError

PathLike = Union[str, Path]


def atomic_write(path: PathLike, write: Callable[[Any], None], overwrite: bool = False) -> Path:
    """Call ``write(binary_file)`` on a temp file next to ``path``, fsync, then rename it to ``path``.

    Raises:
        OutputExistsError: ``path`` exists and ``overwrite`` is False.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise OutputExistsError(str(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=str(path.parent))
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: PathLike, text: str, overwrite: bool = True) -> Path:
    """Write UTF-8 text atomically."""
    return atomic_write(path, lambda f: f.write(text.encode("utf-8")), overwrite)


def atomic_write_json(path: PathLike, obj: Any, overwrite: bool = True, **dump_kwargs: Any) -> Path:
    """Write `obj` as JSON atomically (dump_kwargs go to json.dumps)."""
    return atomic_write_text(path, json.dumps(obj, **dump_kwargs), overwrite)


def sha256_file(path: PathLike, block: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes, read in blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(block), b""):
            h.update(chunk)
    return h.hexdigest()
