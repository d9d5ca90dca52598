"""Atomic file writes and folders (temporary name next to the target, then a rename), and checked JSON reads."""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterator, Optional, Sequence, Union

from ddeval.errors import InputError, OutputExistsError, one_line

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
        os.chmod(tmp, 0o666 & ~_umask())  # the mode open() would give, not mkstemp's 0600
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


def _umask() -> int:
    """The process's umask (read by setting it and setting it back)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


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


# ------------------------------------------------------------------------------------------------ staged folders
@contextlib.contextmanager
def staged_folder(out: PathLike, tag: str, last: Sequence[str] = (), prune: Sequence[str] = ()) -> Iterator[Path]:
    """Yield an empty temporary folder next to ``out``; when the block succeeds, publish its content as ``out``.

    The temporary folder is ``<parent>/.<name>.<tag>-tmp-XXXX`` (a hidden name no reader accepts, so a run killed
    mid-way leaves nothing that looks complete). Publishing (:func:`publish_folder`) is one rename when ``out`` is
    absent or empty; otherwise the files replace their namesakes in ``out`` one by one, the completion markers
    ``last`` (relative paths, e.g. ``gt_cache/index.json``) removed first and moved in last; in the subfolders
    ``prune`` (relative paths the writer owns wholly, e.g. ``samples``) the files the new content lacks are deleted
    once the markers are gone. On an exception the temporary folder is removed.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.{tag}-tmp-", dir=str(out.parent)))
    os.chmod(stage, 0o777 & ~_umask())  # mkdtemp's 0700 would become the published folder's mode
    try:
        yield stage
        publish_folder(stage, out, last, prune)
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def publish_folder(stage: Path, out: Path, last: Sequence[str] = (), prune: Sequence[str] = ()) -> None:
    """Move the files of ``stage`` into ``out`` (see :func:`staged_folder`)."""
    if not out.exists() or (out.is_dir() and not any(out.iterdir())):
        os.replace(stage, out)  # one atomic step (an empty folder is replaced on POSIX)
        return
    files = sorted(p.relative_to(stage) for p in stage.rglob("*") if p.is_file())
    markers = [Path(m) for m in last if Path(m) in files]
    for rel in markers:  # an old marker goes first: the folder reads as incomplete while its files change
        if (out / rel).is_file():
            os.unlink(out / rel)
    for sub in prune:  # stale files of a folder the writer owns (an overwrite with fewer samples)
        for old in (out / sub).rglob("*") if (out / sub).is_dir() else ():
            if old.is_file() and old.relative_to(out) not in files:
                os.unlink(old)
    for rel in [f for f in files if f not in markers] + markers:
        (out / rel).parent.mkdir(parents=True, exist_ok=True)
        os.replace(stage / rel, out / rel)


# ------------------------------------------------------------------------------------------------ checked reads
def read_json(path: PathLike, what: str, fix: str, expect: Optional[type] = None) -> Any:
    """Parse the JSON file ``path``; anything unreadable, truncated or of the wrong top-level type is one
    :class:`InputError` naming ``what`` and the path (``expect``: ``list`` or ``dict``)."""
    path = Path(path)
    where = f"{what} {path}"
    if path.is_dir():
        raise InputError(where, "a JSON file", "a directory", fix)
    if not path.exists():
        raise InputError(where, "a JSON file", "no file there", fix)
    try:
        with open(path, "rb") as f:
            data = json.loads(f.read().decode("utf-8"))
    except OSError as exc:
        raise InputError(where, "a readable JSON file", exc.strerror or type(exc).__name__, fix) from None
    except ValueError as exc:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise InputError(where, "valid JSON", f"a truncated or non-JSON file ({one_line(str(exc))[:120]})",
                         fix) from None
    if expect is not None and not isinstance(data, expect):
        names = {list: "a JSON list", dict: "a JSON object"}
        raise InputError(where, names.get(expect, expect.__name__), names.get(type(data), type(data).__name__),
                         fix)
    return data
