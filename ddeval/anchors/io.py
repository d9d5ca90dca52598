"""Anchor files: ``.npz`` with the anchors and a JSON metadata string (no pickle), SparseDrive ``.npy`` export,
and a loader that checks a file against what a model config expects.

An anchor ``.npz`` holds two arrays:

* ``anchors``: float64, the shape of :func:`expected_shape` (plan (3, K, 6, 2), motion (10, K, 12, 2),
  det (K, 11), map (K, 20, 2)); frames and layouts as in spec/model.md §0.8.
* ``meta``: a 0-d unicode array holding a JSON object with at least the keys of :data:`REQUIRED_META`.

Both load with ``numpy.load(path, allow_pickle=False)``. Every write goes to a temporary file in the target
folder, then ``os.replace``; an existing file is only replaced when ``overwrite=True``.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Optional, Sequence, Tuple, Union

import numpy as np

from ddeval.fileio import atomic_write
from ddeval.errors import InputError, one_line

#: Version of the .npz layout; bump when keys or meanings change.
FORMAT_VERSION = 1
KINDS: Tuple[str, ...] = ("plan", "motion", "det", "map")
#: Default K per kind, as SparseDrive's scripts use.
DEFAULT_K: Dict[str, int] = {"plan": 6, "motion": 6, "det": 900, "map": 100}
#: Metadata keys every anchor file carries.
REQUIRED_META: Tuple[str, ...] = (
    "format_version", "kind", "k", "shape", "frame", "dt", "horizon", "groups", "source", "source_sha256",
    "seed", "n_init", "inertia", "counts", "ddeval_version",
)
_MAP_POINTS = 20
_DET_DIM = 11

PathLike = Union[str, Path]


@dataclass(frozen=True)
class AnchorFile:
    """Anchors and their metadata, as loaded by :func:`load_anchors`.

    Attributes:
        anchors: float64 array, shape ``meta['shape']``.
        meta: the metadata dict (see module docstring); for a bare SparseDrive ``.npy`` only
            ``{"format": "npy", "shape": [...]}``.
        path: the file it came from.
    """

    anchors: np.ndarray
    meta: Dict[str, Any]
    path: str


def expected_shape(kind: str, k: Optional[int] = None) -> Tuple[int, ...]:
    """Shape of the anchor array of ``kind`` with K clusters per group (default K of the kind)."""
    k = DEFAULT_K[_check_kind(kind)] if k is None else int(k)
    return {
        "plan": (3, k, 6, 2),
        "motion": (10, k, 12, 2),
        "det": (k, _DET_DIM),
        "map": (k, _MAP_POINTS, 2),
    }[kind]


def anchor_stem(kind: str, k: int) -> str:
    """SparseDrive's file stem, e.g. ``kmeans_plan_6`` (``data/kmeans/kmeans_plan_6.npy``)."""
    return f"kmeans_{_check_kind(kind)}_{int(k)}"


def save_anchors(path: PathLike, anchors: np.ndarray, meta: Dict[str, Any], overwrite: bool = False) -> Path:
    """Write ``anchors`` and ``meta`` (JSON-serialisable) to ``path`` (.npz), atomically.

    Raises:
        OutputExistsError: ``path`` exists and ``overwrite`` is False.
        InputError: ``meta`` lacks a required key or disagrees with ``anchors``' shape.
    """
    anchors = np.asarray(anchors, dtype=np.float64)
    missing = [key for key in REQUIRED_META if key not in meta]
    if missing:
        raise InputError("anchor metadata", f"keys {list(REQUIRED_META)}", f"missing {missing}")
    if tuple(meta["shape"]) != anchors.shape:
        raise InputError("anchor metadata 'shape'", str(anchors.shape), str(tuple(meta["shape"])))
    text = json.dumps(meta, sort_keys=True)

    def write(f: Any) -> None:
        np.savez(f, anchors=anchors, meta=np.array(text))

    return atomic_write(path, write, overwrite)


def save_npy(path: PathLike, anchors: np.ndarray, overwrite: bool = False) -> Path:
    """Write a bare float64 ``.npy`` as SparseDrive's configs load it (``np.load(path)``), atomically."""
    arr = np.asarray(anchors, dtype=np.float64)
    return atomic_write(path, lambda f: np.save(f, arr, allow_pickle=False), overwrite)


def load_anchors(
    path: PathLike, expect_kind: Optional[str] = None, expect_shape: Optional[Sequence[int]] = None,
) -> AnchorFile:
    """Load an anchor ``.npz`` (or a SparseDrive ``.npy``) and check it against what a model expects.

    Args:
        path: the file.
        expect_kind: the anchor kind the model needs ("plan", "motion", "det", "map"); not checkable for .npy.
        expect_shape: the exact anchor shape the model needs, e.g. (3, 6, 6, 2).

    Raises:
        InputError: missing/unreadable file, unknown format version, or a kind / shape that differs from the
            expectation; the message says expected vs found and how to regenerate the file.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("anchor file", "an existing .npz (or .npy) file", f"no file at {path}", _regen(expect_kind))
    if path.suffix == ".npy":
        anchors = _read_npy(path)
        meta: Dict[str, Any] = {"format": "npy", "shape": list(anchors.shape)}
    else:
        anchors, meta = _read_npz(path)
    _check_expectation(path, anchors, meta, expect_kind, expect_shape)
    return AnchorFile(anchors, meta, str(path))


# ----------------------------------------------------------------------------------------------------------------


def _read_npz(path: Path) -> Tuple[np.ndarray, Dict[str, Any]]:
    try:
        with np.load(path, allow_pickle=False) as z:
            if "anchors" not in z.files or "meta" not in z.files:
                raise InputError(f"anchor file {path}", "arrays 'anchors' and 'meta'", f"arrays {z.files}",
                                 _regen(None))
            anchors = np.asarray(z["anchors"], dtype=np.float64)
            meta = json.loads(str(z["meta"][()]))
    except InputError:
        raise
    except Exception as e:  # noqa: BLE001 -- any bytes: EOFError, BadZipFile, ValueError, KeyError ...
        raise InputError(f"anchor file {path}", "a ddeval anchor .npz",
                         f"unreadable ({type(e).__name__}: {one_line(str(e))[:160]})", _regen(None)) from None
    version = meta.get("format_version")
    if version != FORMAT_VERSION:
        raise InputError(f"anchor file {path} format_version", str(FORMAT_VERSION), str(version),
                         _regen(meta.get("kind")))
    return anchors, meta


def _read_npy(path: Path) -> np.ndarray:
    try:
        return np.asarray(np.load(path, allow_pickle=False), dtype=np.float64)
    except (ValueError, OSError) as e:
        raise InputError(f"anchor file {path}", "a float .npy array", f"unreadable ({e})", _regen(None)) from e


def _check_expectation(
    path: Path, anchors: np.ndarray, meta: Dict[str, Any], kind: Optional[str], shape: Optional[Sequence[int]],
) -> None:
    found_kind = meta.get("kind")
    expected, found = [], []
    if kind is not None and found_kind is not None and found_kind != kind:
        expected.append(f"kind {kind!r}")
        found.append(f"kind {found_kind!r}")
    if shape is not None and tuple(int(s) for s in shape) != anchors.shape:
        expected.append(f"shape {tuple(int(s) for s in shape)}")
        found.append(f"shape {anchors.shape}")
    if expected:
        raise InputError(f"anchor file {path}", ", ".join(expected), ", ".join(found), _regen(kind or found_kind))
    if not np.all(np.isfinite(anchors)):
        raise InputError(f"anchor file {path}", "finite anchors", "NaN/inf values", _regen(kind or found_kind))


def _regen(kind: Optional[str]) -> str:
    which = kind if kind in KINDS else "KIND"
    return f"regenerate it with `ddeval kmeans --infos INFOS/train.pkl --kind {which} --out ANCHOR_DIR`"


def _check_kind(kind: str) -> str:
    if kind not in KINDS:
        raise InputError("anchor kind", f"one of {list(KINDS)}", repr(kind))
    return kind


__all__ = [
    "AnchorFile", "DEFAULT_K", "FORMAT_VERSION", "KINDS", "REQUIRED_META", "anchor_stem",
    "expected_shape", "load_anchors", "save_anchors", "save_npy",
]
