"""Which dataset a nuScenes dataroot holds: real nuScenes or ddeval's synthetic one (with its seed when known).

Both have the same tables and folders, so the answer comes from what ``ddeval make-synthetic`` leaves behind:

1. ``DIR/synthetic_summary.json`` (its run summary: preset and world seed) -> synthetic, seed and preset known;
2. else every ``category.json`` description starting with ``"synthetic "`` (the generator's own category table;
   real nuScenes describes its categories in words) -> synthetic, seed unknown;
3. else the tables are read as real nuScenes; a dataroot that cannot be read gives ``"unknown"``.

``ddeval create-data`` records the answer in the GT cache index (``source``), so scoring knows it even when the
dataroot is gone; ``ddeval score`` writes it into metrics.json (``data``) and ``ddeval compare`` ranks only rows on
the same data.
"""
from __future__ import annotations

import json
import os
from typing import Any, Dict, Optional

__all__ = ["NUSCENES", "SYNTHETIC", "UNKNOWN", "SUMMARY_FILE", "dataroot_origin"]

NUSCENES = "nuScenes"
SYNTHETIC = "ddeval-synthetic"
UNKNOWN = "unknown"
#: The run summary ``ddeval make-synthetic`` writes at the top of its dataroot.
SUMMARY_FILE = "synthetic_summary.json"
_SYNTHETIC_PREFIX = "synthetic "


def _read_json(path: str) -> Optional[Any]:
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def _synthetic_tables(dataroot: str, version: str) -> Optional[bool]:
    """True / False whether the category table is the generator's; None when it cannot be read."""
    table = _read_json(os.path.join(dataroot, version, "category.json"))
    if not isinstance(table, list) or not table:
        return None
    return all(str(c.get("description", "")).startswith(_SYNTHETIC_PREFIX) for c in table if isinstance(c, dict))


def dataroot_origin(dataroot: str, version: str) -> Dict[str, Any]:
    """``{"dataset": "nuScenes" | "ddeval-synthetic" | "unknown", "synthetic_seed", "synthetic_preset",
    "origin_signal"}`` of a dataroot (seed / preset None unless the synthetic run summary records them)."""
    out: Dict[str, Any] = {"dataset": UNKNOWN, "synthetic_seed": None, "synthetic_preset": None,
                           "origin_signal": "dataroot unreadable"}
    summary = _read_json(os.path.join(dataroot, SUMMARY_FILE))
    tables = _synthetic_tables(dataroot, version)
    if isinstance(summary, dict) and "seed" in summary:
        seed = summary.get("seed")
        return dict(out, dataset=SYNTHETIC, synthetic_seed=int(seed) if isinstance(seed, int) else None,
                    synthetic_preset=summary.get("preset"), origin_signal=SUMMARY_FILE)
    if tables is None:
        return out
    if tables:
        return dict(out, dataset=SYNTHETIC, origin_signal="category.json descriptions 'synthetic ...'")
    return dict(out, dataset=NUSCENES, origin_signal="category.json of real nuScenes (no synthetic marker)")
