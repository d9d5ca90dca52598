"""Published nuScenes open-loop numbers, each mapped to the protocol that produced it.

The tables below are the content of ``reference/published_nuscenes.csv`` (planning) and
``reference/published_nuscenes_perception.csv`` (perception) of the project's shared reference folder, with two
columns added to every planning row: the protocol of its L2 numbers and the protocol of its collision numbers, as
names of :data:`ddeval.metrics.protocols.PROTOCOLS` -- or ``sparsedrive_prerelease`` for SparseDrive's pre-release
collision code, which no repository contains and ddeval cannot recompute (its L2 is the released ``sparsedrive`` L2).
``tests/test_compare.py`` checks that these tables equal the CSV files when the reference folder is present.

Every published row is on the full nuScenes val split (v1.0-trainval, 6019 samples: ``PublishedRow.data``);
``ddeval compare`` ranks them only against runs on the same data.

Units as published: L2 in metres, collision rates in **percent** (ddeval's own results carry fractions).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional, Tuple

from ddeval.eval.data_ref import NUSCENES_VAL, DataRef
from ddeval.metrics.protocols import PROTOCOLS

__all__ = ["PublishedRow", "PerceptionRow", "PUBLISHED_PLANNING", "PUBLISHED_PERCEPTION", "PUBLISHED_ONLY_PROTOCOLS",
           "PERCEPTION_PROTOCOLS", "known_protocol", "published_rows"]

#: Protocols that published rows use but ddeval cannot compute.
PUBLISHED_ONLY_PROTOCOLS: Dict[str, str] = {
    "sparsedrive_prerelease": "SparseDrive's pre-release collision code (SparseDrive paper / README 'results in "
                              "paper'); not released, so not reproducible. Its L2 is the released 'sparsedrive' L2.",
}

#: Protocol of each perception column (the ``protocol`` names of ddeval's detection / map / motion results).
PERCEPTION_PROTOCOLS: Dict[str, str] = {
    "det_nds": "nuscenes_detection", "map_map": "sparsedrive_map", "track_amota": "nuscenes_tracking",
    "track_amotp": "nuscenes_tracking", "motion_epa_car": "sparsedrive_motion",
    "motion_minade_car": "sparsedrive_motion", "motion_minfde_car": "sparsedrive_motion",
    "motion_mr_car": "sparsedrive_motion", "plan_col_avg_pct": "sparsedrive", "plan_l2_avg": "sparsedrive",
}


@dataclass(frozen=True)
class PublishedRow:
    """One published planning row.

    Attributes:
        method, input, backbone: as in the CSV.
        l2: (1 s, 2 s, 3 s, avg) in m; col: (1 s, 2 s, 3 s, avg) in %.
        fps: frames per second as published (None when not given).
        source: where the numbers were published; protocol_note: the CSV's description of the convention.
        l2_protocol / col_protocol: protocol names (see the module docstring).
        verified: False where the convention is reported but could not be checked against code (OccNet).
        data: the data the numbers were computed on; every published row: nuScenes v1.0-trainval val (6019 samples).
    """

    method: str
    input: str
    backbone: str
    l2: Tuple[float, float, float, float]
    col: Tuple[float, float, float, float]
    fps: Optional[float]
    source: str
    protocol_note: str
    l2_protocol: str
    col_protocol: str
    verified: bool = True
    data: DataRef = NUSCENES_VAL


@dataclass(frozen=True)
class PerceptionRow:
    """One published perception / summary row: ``metrics`` maps the CSV column to its value (absent = not given)."""

    method: str
    stage: str
    metrics: Dict[str, float]
    source: str


PUBLISHED_PLANNING: Tuple[PublishedRow, ...] = (
    PublishedRow('ST-P3', 'camera', 'EffNet-b4', (1.33, 2.11, 2.90, 2.11), (0.23, 0.62, 1.27, 0.71), 1.6,
                 'DiffusionDrive paper Tab.nuScenes (from ST-P3 paper)',
                 'ST-P3: L2 averaged up to t over 4819 val samples; occupancy grid 0.5 m (vehicle+human); '
                 'axis-aligned ego footprint +0.5 m',
                 'stp3', 'stp3', True),
    PublishedRow('UniAD', 'camera', 'ResNet-101', (0.45, 0.70, 1.04, 0.73), (0.62, 0.58, 0.63, 0.61), 1.8,
                 "DiffusionDrive paper Tab.nuScenes (SparseDrive's re-evaluation of the UniAD checkpoint)",
                 'SparseDrive protocol (pre-release collision code): L2 averaged up to t over 5119 samples; '
                 'box-polygon collision',
                 'sparsedrive', 'sparsedrive_prerelease', True),
    PublishedRow('UniAD (own paper)', 'camera', 'ResNet-101', (0.48, 0.96, 1.65, 1.03), (0.05, 0.17, 0.71, 0.31), None,
                 'UniAD paper as repeated in VAD and AD-MLP READMEs',
                 'UniAD protocol: per-step value at t over 6019 samples (masked); occupancy grid vehicles only',
                 'uniad', 'uniad', True),
    PublishedRow('OccNet', 'camera', 'ResNet-50', (1.29, 2.13, 2.99, 2.14), (0.21, 0.59, 1.37, 0.72), 2.6,
                 'DiffusionDrive paper Tab.nuScenes',
                 'reported as ST-P3 protocol (unverified)',
                 'stp3', 'stp3', False),
    PublishedRow('VAD', 'camera', 'ResNet-50', (0.41, 0.70, 1.05, 0.72), (0.07, 0.17, 0.41, 0.22), 4.5,
                 'DiffusionDrive paper Tab.nuScenes (VAD paper)',
                 'VAD protocol: L2 averaged up to t over 5119 samples; occupancy grid built from current GT '
                 'agents moved along GT futures; axis-aligned footprint',
                 'vad', 'vad', True),
    PublishedRow('SparseDrive', 'camera', 'ResNet-50', (0.29, 0.58, 0.96, 0.61), (0.01, 0.05, 0.18, 0.08), 9.0,
                 'DiffusionDrive paper Tab.nuScenes (SparseDrive paper)',
                 'SparseDrive protocol (pre-release collision code)',
                 'sparsedrive', 'sparsedrive_prerelease', True),
    PublishedRow('SparseDrive (released code)',
                 'camera', 'ResNet-50', (0.30, 0.58, 0.95, 0.61), (0.01, 0.05, 0.23, 0.10), None,
                 'SparseDrive README',
                 'SparseDrive protocol (released planning_eval): L2 averaged up to t over 5119 samples; ego '
                 'box vs future GT boxes (shapely intersects)',
                 'sparsedrive', 'sparsedrive', True),
    PublishedRow('DiffusionDrive', 'camera', 'ResNet-50', (0.27, 0.54, 0.90, 0.57), (0.03, 0.05, 0.16, 0.08), 8.2,
                 'DiffusionDrive paper Tab.nuScenes',
                 'SparseDrive protocol (released planning_eval)',
                 'sparsedrive', 'sparsedrive', True),
    PublishedRow('UniAD (re-evaluated by SparseDrive released code)',
                 'camera', 'ResNet-101', (0.45, 0.70, 1.04, 0.73), (0.66, 0.66, 0.72, 0.68), None,
                 'SparseDrive README (detailed results for planning)',
                 'SparseDrive protocol (released planning_eval)',
                 'sparsedrive', 'sparsedrive', True),
    PublishedRow('UniAD-wo-post-optim (re-evaluated by SparseDrive released code)',
                 'camera', 'ResNet-101', (0.32, 0.58, 0.94, 0.61), (0.17, 0.27, 0.42, 0.29), None,
                 'SparseDrive README (detailed results for planning)',
                 'SparseDrive protocol (released planning_eval)',
                 'sparsedrive', 'sparsedrive', True),
    PublishedRow('VAD (re-evaluated by SparseDrive released code)',
                 'camera', 'ResNet-50', (0.41, 0.70, 1.05, 0.72), (0.03, 0.21, 0.49, 0.24), None,
                 'SparseDrive README (detailed results for planning)',
                 'SparseDrive protocol (released planning_eval)',
                 'sparsedrive', 'sparsedrive', True),
    PublishedRow('VAD (re-evaluated by SparseDrive pre-release code)',
                 'camera', 'ResNet-50', (0.41, 0.70, 1.05, 0.72), (0.03, 0.19, 0.43, 0.21), 4.5,
                 'SparseDrive README (results in paper)',
                 'SparseDrive protocol (pre-release collision code)',
                 'sparsedrive', 'sparsedrive_prerelease', True),
    PublishedRow('SparseDrive-B', 'camera', 'ResNet-101', (0.29, 0.55, 0.91, 0.58), (0.01, 0.02, 0.13, 0.06), 7.3,
                 'SparseDrive README (results in paper)',
                 'SparseDrive protocol (pre-release collision code)',
                 'sparsedrive', 'sparsedrive_prerelease', True),
)

PUBLISHED_PERCEPTION: Tuple[PerceptionRow, ...] = (
    PerceptionRow('SparseDrive-S', 'stage1 (released ckpt)', {
        'det_nds': 0.5260,
        'map_map': 0.5689,
        'track_amota': 0.385,
        'track_amotp': 1.260,
    },
                  'SparseDrive README (results of released checkpoint)'),
    PerceptionRow('SparseDrive-S', 'stage2 (released ckpt)', {
        'det_nds': 0.5257,
        'map_map': 0.5656,
        'track_amota': 0.372,
        'track_amotp': 1.248,
        'motion_epa_car': 0.492,
        'motion_minade_car': 0.61,
        'motion_minfde_car': 0.95,
        'motion_mr_car': 0.133,
        'plan_col_avg_pct': 0.097,
        'plan_l2_avg': 0.61,
    },
                  'SparseDrive README (results of released checkpoint)'),
    PerceptionRow('SparseDrive-S', 'paper', {
        'det_nds': 0.525,
        'track_amota': 0.386,
        'motion_minade_car': 0.62,
        'plan_col_avg_pct': 0.08,
        'plan_l2_avg': 0.61,
    },
                  'SparseDrive README (results in paper)'),
    PerceptionRow('SparseDrive-B', 'paper', {
        'det_nds': 0.588,
        'track_amota': 0.501,
        'motion_minade_car': 0.60,
        'plan_col_avg_pct': 0.06,
        'plan_l2_avg': 0.58,
    },
                  'SparseDrive README (results in paper)'),
    PerceptionRow('UniAD', 'paper (as listed by SparseDrive)', {
        'det_nds': 0.498,
        'track_amota': 0.359,
        'motion_minade_car': 0.71,
        'plan_col_avg_pct': 0.61,
        'plan_l2_avg': 0.73,
    },
                  'SparseDrive README (results in paper)'),
)


def known_protocol(name: str) -> bool:
    """True for a protocol of ``ddeval.metrics.protocols`` or one of :data:`PUBLISHED_ONLY_PROTOCOLS`."""
    return name in PROTOCOLS or name in PUBLISHED_ONLY_PROTOCOLS


def published_rows(methods: Optional[Tuple[str, ...]] = None) -> Tuple[PublishedRow, ...]:
    """The planning rows, all or those whose ``method`` is listed (unknown names raise ``KeyError``)."""
    if methods is None:
        return PUBLISHED_PLANNING
    by_name = {r.method: r for r in PUBLISHED_PLANNING}
    missing = [m for m in methods if m not in by_name]
    if missing:
        raise KeyError(f"unknown published method(s) {missing}; known: {sorted(by_name)}")
    return tuple(by_name[m] for m in methods)
