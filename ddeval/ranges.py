"""Many index ranges at once (CSR style), vectorised: the one home of the start / count expansion."""
from __future__ import annotations

from typing import Tuple

import numpy as np


def expand_ranges(starts: np.ndarray, counts: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Ranges ``starts[i] .. starts[i] + counts[i] - 1``, concatenated in order.

    starts, counts: (N,) integers (counts >= 0). Returns (owner (R,), index (R,)), R = counts.sum(): ``owner[r]`` is
    the range row r belongs to and ``index[r]`` its value. ``expand_ranges([5, 0], [2, 3])`` -> owner [0, 0, 1, 1, 1],
    index [5, 6, 0, 1, 2]."""
    starts = np.asarray(starts, dtype=np.int64).reshape(-1)
    counts = np.asarray(counts, dtype=np.int64).reshape(-1)
    owner = np.repeat(np.arange(len(counts)), counts)
    shift = starts - (np.cumsum(counts) - counts)  # per range: value minus position in the concatenation
    return owner, np.repeat(shift, counts) + np.arange(int(counts.sum()))
