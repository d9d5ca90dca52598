"""The data a row of numbers was computed on (dataset, synthetic seed, version, split, samples): metrics.json's
``data`` block, and the key that ``ddeval compare`` ranks rows within.

``ddeval score`` writes::

    "data": {"dataset": "nuScenes" | "ddeval-synthetic" | "unknown", "synthetic_seed": 0 | null,
             "synthetic_preset": "mini" | null, "version": "v1.0-mini", "split": "val",
             "samples": 81, "scored": 81, "origin_signal": "synthetic_summary.json",
             "perception": "ground truth (clean)" | "ground truth (position 0.5 m, seed 0)"}  # GT track only

``samples`` is the GT split's size, ``scored`` the samples the run has predictions for. Two rows are on the same data
when dataset, seed, version, split, samples and scored agree; a row without a block (a metrics.json written before
the block existed) or of dataset ``unknown`` is on unknown data and is the same as no other row. ``perception`` is
set only for runs on the ground-truth-perception track (``meta.inputs.perception == "ground_truth"``, with its
noise); it is part of the key, so such rows are never ranked with camera rows (or rows of other noise), whose
``perception`` is null.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Dict, Mapping, Optional

from ddeval.data.origin import NUSCENES, SYNTHETIC, UNKNOWN, dataroot_origin

__all__ = ["DataRef", "data_block", "NUSCENES_VAL"]


@dataclass(frozen=True)
class DataRef:
    """What a row was computed on; ``dataset`` None = not recorded (old metrics.json)."""

    dataset: Optional[str] = None
    version: Optional[str] = None
    split: Optional[str] = None
    samples: Optional[int] = None
    scored: Optional[int] = None
    synthetic_seed: Optional[int] = None
    synthetic_preset: Optional[str] = None
    perception: Optional[str] = None

    @classmethod
    def from_block(cls, block: Optional[Mapping[str, Any]]) -> "DataRef":
        """From metrics.json's ``data`` block (None or not a mapping -> not recorded)."""
        if not isinstance(block, Mapping) or not block.get("dataset"):
            return cls()
        fields = ("version", "split", "samples", "scored", "synthetic_seed", "synthetic_preset", "perception")
        return cls(str(block["dataset"]), **{k: block.get(k) for k in fields})

    @property
    def known(self) -> bool:
        """Whether the dataset is known (rows of unknown data are ranked with no other row)."""
        return self.dataset not in (None, UNKNOWN)

    def label(self) -> str:
        """One line, e.g. ``nuScenes v1.0-trainval val, 6019 samples`` or
        ``ddeval-synthetic (seed 0, preset mini) v1.0-mini val, 81 samples``."""
        if self.dataset is None:
            return "unknown data (metrics.json without a 'data' block: re-run `ddeval score`)"
        name = self.dataset if self.known else "unknown dataset"
        if self.dataset == SYNTHETIC:
            extra = [f"seed {self.synthetic_seed}" if self.synthetic_seed is not None else "seed unknown"]
            extra += [f"preset {self.synthetic_preset}"] if self.synthetic_preset else []
            name += f" ({', '.join(extra)})"
        count = f"{self.samples} samples" if self.scored in (None, self.samples) else \
            f"{self.scored} of {self.samples} samples"
        track = f", perception: {self.perception}" if self.perception else ""
        return f"{name} {self.version or '?'} {self.split or '?'}, {count}{track}"


#: The data of every published nuScenes open-loop row: the full val split of v1.0-trainval.
NUSCENES_VAL = DataRef(NUSCENES, "v1.0-trainval", "val", 6019, 6019)


def perception_track(inputs: Optional[Mapping[str, Any]]) -> Optional[str]:
    """The ``perception`` of a data block from a predictions file's ``meta.inputs``: ``ground truth (<noise>)`` on
    the GT track, None otherwise (camera perception, or none)."""
    if not isinstance(inputs, Mapping) or inputs.get("perception") != "ground_truth":
        return None
    from ddeval.data.perception_noise import PerceptionNoise

    noise = inputs.get("perception_noise") or {}
    known = {k: v for k, v in noise.items() if k in PerceptionNoise.__dataclass_fields__}
    return f"ground truth ({PerceptionNoise(**known).summary()})"


def data_block(source: Mapping[str, Any], split: str, samples: int, scored: int,
               perception: Optional[str] = None) -> Dict[str, Any]:
    """metrics.json's ``data`` block from the GT cache index's ``source`` (what ``create-data`` recorded) and the
    run's perception track (:func:`perception_track`).

    A cache written before ``create-data`` recorded the dataset gets it from its dataroot when that still exists.
    """
    origin = {k: source.get(k) for k in ("dataset", "synthetic_seed", "synthetic_preset", "origin_signal")}
    if not origin["dataset"]:
        root, version = source.get("dataroot"), source.get("version")
        origin = dataroot_origin(root, version) if root and version and os.path.isdir(root) else \
            dict(origin, dataset=UNKNOWN, origin_signal="not in the GT cache index; dataroot not found")
    block = {"dataset": origin["dataset"], "synthetic_seed": origin["synthetic_seed"],
             "synthetic_preset": origin["synthetic_preset"], "version": source.get("version"), "split": split,
             "samples": int(samples), "scored": int(scored), "origin_signal": origin["origin_signal"]}
    return {**block, "perception": perception} if perception else block
