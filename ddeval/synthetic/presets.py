"""The scene lists of the synthetic releases: per preset, its scenes (name, location, keyframes), logs and version.

`mini` holds the 10 scenes of the real v1.0-mini with their real locations and keyframe counts. `trainval` holds
the 850 scenes of v1.0-trainval under their real names and split membership (the devkit's
`nuscenes.utils.splits.train` / `val`); their locations, logs and keyframe counts are made up (see
`trainval_preset`), and sum to the real totals (34,149 samples; train 28,130 in 700 scenes, val 6,019 in 150).
"""
from __future__ import annotations

import hashlib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Callable, Dict, Iterator, List, Optional, Sequence, Tuple

# The ten scenes of the real v1.0-mini, with their locations and keyframe counts (323 train + 81 val samples).
MINI_SCENES = (
    ("scene-0061", "singapore-onenorth", 39), ("scene-0103", "boston-seaport", 40),
    ("scene-0553", "boston-seaport", 41), ("scene-0655", "boston-seaport", 41),
    ("scene-0757", "boston-seaport", 41), ("scene-0796", "singapore-queenstown", 40),
    ("scene-0916", "singapore-queenstown", 41), ("scene-1077", "singapore-hollandvillage", 41),
    ("scene-1094", "singapore-hollandvillage", 40), ("scene-1100", "singapore-hollandvillage", 40),
)
# Trainval locations by scene number: contiguous ranges (last scene number, location), chosen so that the ten mini
# scenes keep their real locations (82 One North, 522 Boston Seaport, 180 Queenstown, 66 Holland Village scenes).
LOCATION_RANGES = ((99, "singapore-onenorth"), (780, "boston-seaport"), (1040, "singapore-queenstown"),
                   (10_000, "singapore-hollandvillage"))
TRAINVAL_SAMPLES = {"train": 28_130, "val": 6_019}  # real v1.0-trainval keyframes per split
SHORT_SCENE_SHARE = 0.05  # share of the non-mini trainval scenes with 39 keyframes (the rest have 40 or 41)
SCENES_PER_LOG = 12  # trainval: consecutive scenes of one location share a log, at most this many


@dataclass(frozen=True)
class LogSlot:
    """Where a scene was recorded: log `number` of the release, `slot`-th scene of it, and the log's first scene
    (the log's token and name derive from it, so a log written with any subset of its scenes is the same)."""

    number: int
    slot: int
    first_scene: str


@dataclass(frozen=True)
class Preset:
    """Which scenes (name, location, keyframes), how many lidar sweeps between keyframes, the version folder, and
    per scene (log number, slot in the log); `logs` None: every scene has a log of its own."""

    scenes: Tuple[Tuple[str, str, int], ...]
    sweeps: int
    min_turn_share: float = 0.0  # re-draw a scene until left and right each cover this share of its keyframes
    version: str = "v1.0-mini"
    logs: Optional[Tuple[Tuple[int, int], ...]] = None

    def log_slot(self, index: int) -> LogSlot:
        """The log of scene `index`."""
        number, slot = self.logs[index] if self.logs is not None else (index, 0)
        return LogSlot(number, slot, self.scenes[index - slot][0])

    def indices(self, names: Optional[Sequence[str]]) -> List[int]:
        """Indices (in preset order) of the scenes `names`; all scenes for None. Unknown names raise InputError."""
        from ddeval.errors import InputError

        if names is None:
            return list(range(len(self.scenes)))
        index = {s[0]: k for k, s in enumerate(self.scenes)}
        unknown = [n for n in names if n not in index]
        if unknown or not names:
            raise InputError("--scenes", f"scene names of the preset (e.g. {self.scenes[0][0]})",
                             ", ".join(unknown) or "no name", "list the scenes with `--scenes NAME [NAME ...]`")
        return sorted({index[n] for n in names})


def location_of(scene_name: str) -> str:
    """The trainval location of a scene, from its number (LOCATION_RANGES)."""
    number = int(scene_name.split("-")[1])
    return next(loc for last, loc in LOCATION_RANGES if number <= last)


def keyframe_counts(names: Sequence[str], total: int, fixed: Dict[str, int]) -> Dict[str, int]:
    """Keyframes per scene, summing to `total`: `fixed` scenes as given; of the others, SHORT_SCENE_SHARE have 39
    and the rest 40 or 41, picked in the order of an MD5 hash of the name (stable, spread over the list)."""
    free = sorted((n for n in names if n not in fixed), key=lambda n: hashlib.md5(n.encode()).hexdigest())
    short = round(SHORT_SCENE_SHARE * len(free))
    long = total - sum(fixed[n] for n in names if n in fixed) - 40 * len(free) + short
    if not (0 <= long and long + short <= len(free)):
        raise ValueError(f"{total} keyframes cannot be spread over {len(free)} scenes of 39-41 keyframes")
    counts = {n: 41 if k < long else 39 if k < long + short else 40 for k, n in enumerate(free)}
    return {n: fixed.get(n, counts.get(n)) for n in names}


def group_logs(scenes: Sequence[Tuple[str, str, int]], per_log: int = SCENES_PER_LOG) -> Tuple[Tuple[int, int], ...]:
    """(log number, slot) per scene: runs of consecutive scenes at one location, cut every `per_log` scenes."""
    out: List[Tuple[int, int]] = []
    for k, (_, location, _) in enumerate(scenes):
        if k and location == scenes[k - 1][1] and out[-1][1] + 1 < per_log:
            out.append((out[-1][0], out[-1][1] + 1))
        else:
            out.append((out[-1][0] + 1 if out else 0, 0))
    return tuple(out)


def trainval_preset() -> Preset:
    """The 850 v1.0-trainval scenes in name order; mini scenes keep their mini location and keyframe count."""
    from nuscenes.utils import splits

    mini = {name: (location, n) for name, location, n in MINI_SCENES}
    counts: Dict[str, int] = {}
    for split in ("train", "val"):
        names = getattr(splits, split)
        counts.update(keyframe_counts(names, TRAINVAL_SAMPLES[split], {n: mini[n][1] for n in names if n in mini}))
    scenes = tuple((name, mini[name][0] if name in mini else location_of(name), counts[name])
                   for name in sorted(counts))
    return Preset(scenes, sweeps=1, version="v1.0-trainval", logs=group_logs(scenes))


class _LazyPresets(Mapping):
    """name -> Preset, each built on first use (the trainval list reads the devkit's split lists)."""

    def __init__(self, builders: Dict[str, Callable[[], Preset]]):
        self._builders = builders
        self._built: Dict[str, Preset] = {}

    def __getitem__(self, name: str) -> Preset:
        if name not in self._built:
            self._built[name] = self._builders[name]()
        return self._built[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._builders)

    def __len__(self) -> int:
        return len(self._builders)


PRESETS: Mapping = _LazyPresets({
    "mini": lambda: Preset(MINI_SCENES, sweeps=1, min_turn_share=0.15),
    # one mini_train and one mini_val scene, small enough for unit tests
    "tiny": lambda: Preset((("scene-0061", "singapore-onenorth", 10), ("scene-0103", "boston-seaport", 10)), sweeps=1),
    "trainval": trainval_preset,
})
