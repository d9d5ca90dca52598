"""Reading info pickles (SparseDrive schema, ``{'infos': [...], 'metadata': {...}}``): the one reader of them.

Info pickles are loaded with :mod:`pickle`, which can run arbitrary code: only load files from a trusted source
(your own ``ddeval create-data`` output or SparseDrive's converter).
"""
from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any, Dict, List, Mapping, Sequence, Tuple

from ddeval.errors import InputError, one_line

#: How to get a valid info file (every info-file error says it).
INFOS_FIX = ("build the infos with `ddeval create-data` or SparseDrive's tools/data_converter (train/val splits; "
             "the test split has no gt_* fields)")


def load_infos(path: str | Path) -> Tuple[List[Mapping[str, Any]], Dict[str, Any]]:
    """Read an info pickle and sort the infos by ``timestamp`` (stable), as SparseDrive's dataset does.

    Args:
        path: e.g. ``data/infos/train.pkl`` or SparseDrive's ``nuscenes_infos_train.pkl``.

    Returns:
        (infos sorted by timestamp, metadata dict).

    Raises:
        InputError: no such file, a file that does not unpickle, or not the ``{'infos': [...]}`` layout.
    """
    path = Path(path)
    if not path.is_file():
        found = "a directory" if path.is_dir() else "no file"
        raise InputError(f"infos file {path}", "an existing info pickle (train.pkl / val.pkl)", found, INFOS_FIX)
    obj = _unpickle(path)
    if not isinstance(obj, dict) or not isinstance(obj.get("infos"), list):
        found = type(obj).__name__ if not isinstance(obj, dict) else f"a dict with keys {sorted(obj)}"
        raise InputError(f"infos file {path}", "a dict with an 'infos' list and a 'metadata' dict", found,
                         INFOS_FIX)
    infos = obj["infos"]
    for i, info in enumerate(infos):
        if not isinstance(info, Mapping) or "timestamp" not in info:
            found = f"a dict with keys {sorted(info)}" if isinstance(info, Mapping) else type(info).__name__
            raise InputError(f"infos file {path}, info {i}", "a dict with a 'timestamp'", found, INFOS_FIX)
    return sorted(infos, key=lambda e: e["timestamp"]), dict(obj.get("metadata") or {})


def _unpickle(path: Path) -> Any:
    """``pickle.load`` of a trusted file, with a truncated or foreign file reported as an :class:`InputError`."""
    try:
        with open(path, "rb") as f:
            return pickle.load(f)  # trusted input only (module docstring)
    except Exception as exc:  # noqa: BLE001 -- any bytes: the unpickler raises almost anything
        raise InputError(f"infos file {path}", "a pickle written by `ddeval create-data`",
                         f"a file that does not unpickle ({type(exc).__name__}: {one_line(str(exc))[:160]})",
                         INFOS_FIX) from None


def require_fields(infos: Sequence[Mapping[str, Any]], fields: Sequence[str], purpose: str) -> None:
    """Raise one :class:`InputError` naming the first info record (index and token) that lacks one of ``fields``
    that ``purpose`` (e.g. "the ego-status batches of `ddeval train`") reads; an empty list is an error too."""
    if len(infos) == 0:
        raise InputError(f"infos for {purpose}", "at least one info record", "an empty 'infos' list", INFOS_FIX)
    for i, info in enumerate(infos):
        missing = [f for f in fields if f not in info]
        if missing:
            raise InputError(f"info {i} (token {info.get('token')}) for {purpose}", f"fields {list(fields)}",
                             f"missing {missing}", INFOS_FIX)
