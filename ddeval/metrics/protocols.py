"""Named, versioned, frozen planning-metric protocols ("protocol cards") and their obstacle selection rules.

Each card records every setting that changes an L2 / collision number under one published convention: horizon, dt,
averaging rule, collision test, ego size and forward offset, grid layout, rasterisation rule, obstacle selection and
sample skipping. ``docs/conventions.md`` explains each card and names the reference file it reproduces.

Frames: every public input is in the current LIDAR_TOP frame (x right, y forward, metres). The grid protocols map
that frame onto their own grid axes; the mapping is part of the card (``grid_axes``, ``lidar_to_grid_frame``).
BEV-Planner's ego frame depends on the sample's LIDAR_TOP calibration, passed per sample as ``lidar2ego``.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Dict, Optional, Sequence, Tuple

import numpy as np
import pandas as pd

from ddeval.errors import InputError
from ddeval.vocab import CATEGORY_TO_CLASS, HUMAN_CLASSES, VEHICLE_CLASSES

#: Card fields that document a protocol but change no number (no code path reads them).
METADATA_FIELDS: Tuple[str, ...] = ("name", "version", "reference", "dt", "obj_col_meaning", "notes")
#: ``obstacle_points`` rules: which per-box point counts an obstacle needs.
POINT_RULES: Tuple[str, ...] = ("none", "lidar", "lidar+radar")

CONVENTIONS: Tuple[str, ...] = ("avg_up_to_t", "at_t", "any_up_to_t")


@dataclass(frozen=True)
class PlanningProtocol:
    """A frozen description of one published planning-metric convention.

    Attributes:
        name: registry key, e.g. ``"sparsedrive"``.
        version: bumped whenever a number computed under this card could change.
        reference: repository, commit and file(s) whose behaviour this card reproduces.
        horizon: number of future steps T (6 = 3 s).
        dt: seconds between steps.
        report_steps: 1-based steps of the 1 s / 2 s / 3 s columns.
        l2_convention / col_convention: the convention of the published table ("avg_up_to_t", "at_t" or
            "any_up_to_t" = fraction of samples with a collision at any step up to t).
        sample_rule: "full_mask" (skip samples whose T-step GT mask is not all ones) or "all" (keep all, mask steps).
        collision_test: "box_polygon" (ego box vs obstacle boxes, shapely ``intersects``) or "grid_footprint".
        ego_length / ego_width: ego box in metres.
        forward_offset: metres the footprint centre is moved forward from the waypoint.
        offset_along_yaw: the offset follows the ego heading (SparseDrive's box centre moves along the trajectory
            yaw; BEV-Planner's rotated footprint carries its offset with it) instead of the frame's forward axis.
        yaw_rule: heading of the ego box / footprint: "sparsedrive_central_diff" (:func:`ddeval.metrics.
            planning_geometry.sparsedrive_yaw`), "none" (axis aligned, straight ahead) or "bevplanner_segment"
            (the segment from the previous waypoint, 0 below 1 m).
        grid_bound: grid half-extent in metres (grid covers [-bound, bound]).
        grid_res: cell size in metres.
        grid_axes: how the protocol frame (the lidar frame, x right, y forward; BEV-Planner: its ego axes, x
            forward, y left, see ``lidar_to_grid_frame``) maps onto (row, col) of the grid, e.g. "row=+y,col=-x"
            (ST-P3: row forward, col left); read by the labels, the footprint and the point check.
        label_rounding: vertex rule of the obstacle rasteriser: "round" (``np.round((v + bound) / res)``) or
            "trunc" (``int((v - bx) / res)``).
        point_lookup: formula of the centre-point check (``obj_col``): "stp3" (trunc((v - bx)/res) on the grid
            axes), "vad_bug" (the same with -bx/2 in place of -bx) or "bevplanner" (the "stp3" formula; named apart
            because it has no one-cell offset against its truncating labels).
        footprint_rows: "stp3" (row = trunc(s fwd/res + r), s the row sign) or "vad" (row = trunc(H - (fwd/res +
            r)), VAD's mirrored rows).
        obj_col_meaning: what ``obj_col`` counts under this card.
        obstacles: the obstacle class / source rule, see :func:`select_obstacles`: "all" (any annotation),
            "vehicle+human" (ST-P3: nuScenes category containing "vehicle" or "human"), "vehicle" (the 7 vehicle
            detection classes) or "vad_current_agents" (the current agents, moved along their GT futures).
        obstacle_points: point-count filter of an obstacle, one of :data:`POINT_RULES`: "lidar" (num_lidar_pts
            > 0), "lidar+radar" (num_lidar_pts + num_radar_pts > 0) or "none".
        obstacle_history: "none", or "seen" (ST-P3): a future box counts only when its instance is among the
            vehicle / human annotations with visibility bin > 1 in the sample's own keyframe and its
            ``min_past_frames`` earlier ones (:func:`seen_instances`).
        masked_step_occupancy: "ignore_frame" makes a step with GT mask 0 fully occupied (UniAD's 255 frames).
        lidar_to_grid_frame: extra frame map applied to trajectories and boxes before the grid step.
        obstacle_forward_shift: metres added along the protocol frame's forward axis to obstacle boxes and road
            boundaries only (not to trajectories): the lidar's position in a reference grid whose origin is the ego
            (rear axle) while its trajectories are lidar displacements (BEV-Planner: 0.985793 m). Used with the
            nominal calibration only; ``evaluate_planning(lidar2ego=...)`` replaces it by each sample's own.
        reported_col_key: which counter the published "Col." column is (read by ``ddeval score``'s tables).
        min_past_frames: keyframes of the same scene a sample needs before it (ST-P3: 2); applied by ``ddeval
            score`` (:func:`ddeval.metrics.obstacles.history_keep`), which alone sees the scene history.
        accumulator: how per-sample values become the dataset numbers. "float32_per_step": per-step float32
            accumulators summed over the samples in order and divided by N, the table taken from those per-step
            values (SparseDrive, ST-P3, UniAD); "per_sample": each sample's own summary up to t (ADE of the first
            k steps, mean or max of its flags), averaged over samples as Python floats (VAD, BEV-Planner).
        prefix_mean: how an avg-up-to-t column is taken from per-step values: "float64" (numpy mean of the
            float32 values, SparseDrive) or "float32" (torch ``value[:k].mean()`` in float32: ST-P3's three
            metric instances, UniAD's ``planning_evaluation_strategy="stp3"``).
        l2_masked: the squared step error is multiplied by the GT mask before the square root (SparseDrive,
            UniAD: masked steps give L2 = 0 and still count).
        col_convention_overrides: (counter, convention) pairs for counters whose published convention is not
            ``col_convention`` (BEV-Planner: ``obj_col_plus`` is averaged over the steps, not maxed).
        notes: free text (history of the card's versions).

    Fields read by no code path, kept as documentation: ``name``, ``version``, ``reference``, ``dt``,
    ``obj_col_meaning``, ``notes`` (:data:`METADATA_FIELDS`). Every other field changes a number or a table, and
    the code reads it (``tests/test_metrics_cards.py`` checks both).
    """

    name: str
    version: str
    reference: str
    horizon: int = 6
    dt: float = 0.5
    report_steps: Tuple[int, int, int] = (2, 4, 6)
    l2_convention: str = "avg_up_to_t"
    col_convention: str = "avg_up_to_t"
    sample_rule: str = "full_mask"
    collision_test: str = "grid_footprint"
    ego_length: float = 4.084
    ego_width: float = 1.85
    forward_offset: float = 0.5
    offset_along_yaw: bool = False
    yaw_rule: str = "none"
    grid_bound: float = 50.0
    grid_res: float = 0.5
    grid_axes: str = "row=+y,col=-x"
    label_rounding: str = "round"
    point_lookup: str = "stp3"
    footprint_rows: str = "stp3"
    obj_col_meaning: str = "predicted centre point on an occupied cell, GT-colliding steps excluded"
    obstacles: str = "vehicle+human"
    obstacle_points: str = "none"
    obstacle_history: str = "none"
    masked_step_occupancy: str = "none"
    lidar_to_grid_frame: str = "identity"
    obstacle_forward_shift: float = 0.0
    reported_col_key: str = "obj_box_col"
    min_past_frames: int = 0
    accumulator: str = "float32_per_step"
    prefix_mean: str = "float64"
    l2_masked: bool = False
    col_convention_overrides: Tuple[Tuple[str, str], ...] = ()
    notes: str = ""

    @property
    def ego_frame(self) -> bool:
        """True when the protocol works in the ego (rear-axle) frame (BEV-Planner), so that each sample's
        LIDAR_TOP -> ego calibration matters; the others are lidar-frame."""
        return self.lidar_to_grid_frame.startswith("ego_axes")

    @property
    def grid_size(self) -> int:
        """Number of cells per grid side (200 for 0.5 m, 1000 for 0.1 m)."""
        return int(round(2 * self.grid_bound / self.grid_res))

    def to_dict(self) -> Dict[str, object]:
        """JSON-serialisable card."""
        d = dataclasses.asdict(self)
        d["report_steps"] = list(self.report_steps)
        d["col_convention_overrides"] = [list(p) for p in self.col_convention_overrides]
        d["grid_size"] = self.grid_size if self.collision_test == "grid_footprint" else None
        return d


_SD_REF = ("swc-17/SparseDrive@ec0225d = hustvl/DiffusionDrive@nusc ae54fd8: "
           "projects/mmdet3d_plugin/datasets/evaluation/planning/planning_eval.py, datasets/utils.py "
           "(box3d_to_corners)")

PROTOCOLS: Dict[str, PlanningProtocol] = {
    "sparsedrive": PlanningProtocol(
        name="sparsedrive", version="1.0", reference=_SD_REF,
        collision_test="box_polygon", yaw_rule="sparsedrive_central_diff", offset_along_yaw=True,
        grid_bound=float("nan"), grid_res=float("nan"), grid_axes="n/a", label_rounding="n/a",
        point_lookup="n/a", footprint_rows="n/a",
        obj_col_meaning="GT trajectory's own box collision rate (not a prediction metric)",
        obstacles="all", obstacle_points="lidar", l2_masked=True,
        notes="DiffusionDrive's released nuScenes evaluation; Col. = obj_box_col",
    ),
    "stp3": PlanningProtocol(
        name="stp3", version="1.1",
        reference="OpenDriveLab/ST-P3@6b11e13: stp3/metrics.py (PlanningMetric), evaluate.py; "
                  "= E2E-AD/AD-MLP@4b93ba0 deps/stp3/stp3/planning_metrics.py, evaluate_for_mlp.py",
        grid_axes="row=+y,col=-x", obstacles="vehicle+human", obstacle_history="seen", min_past_frames=2,
        prefix_mean="float32",
        notes="AD-MLP gives identical numbers; the 3-past/present-frames rule (4819 of 6019 val samples) is "
              "min_past_frames=2: ddeval score applies it from the GT cache; evaluate_planning callers pass "
              "only those samples. 1.1 (GT cache v4): obstacles are every future box (no lidar-point filter; 1.0 "
              "kept >= 1 lidar point) whose nuScenes category contains 'vehicle' or 'human' (1.0 missed emergency "
              "vehicles) and whose instance was annotated with visibility > 0-40 % in the sample's keyframe or "
              "its 2 earlier ones (1.0 had no instance rule)",
    ),
    "vad": PlanningProtocol(
        name="vad", version="1.1",
        reference="hustvl/VAD@1044de3: projects/mmdet3d_plugin/VAD/planner/metric_stp3.py, VAD/VAD.py "
                  "(compute_planner_metric_stp3), datasets/nuscenes_vad_dataset.py (evaluate)",
        grid_axes="row=-y,col=+x", footprint_rows="vad", point_lookup="vad_bug",
        obj_col_meaning="centre point check with VAD's -bx/2 bug (reads a cell ~25 m away): meaningless",
        obstacles="vad_current_agents", obstacle_points="lidar", accumulator="per_sample",
        notes="1.1: the current agents need >= 1 lidar point (the test set's use_valid_flag=False mask; 1.0 kept "
              "agents without points) and a detection class name (wheelchairs, strollers and personal-mobility "
              "riders were counted as pedestrians in 1.0)",
    ),
    "uniad": PlanningProtocol(
        name="uniad", version="1.1",
        reference="OpenDriveLab/UniAD@main: uniad/dense_heads/planning_head_plugin/planning_metrics.py, "
                  "datasets/nuscenes_e2e_dataset.py (evaluate, planning_evaluation_strategy='uniad')",
        l2_convention="at_t", col_convention="at_t", sample_rule="all", grid_axes="row=+y,col=+x",
        obstacles="vehicle", obstacle_points="none", masked_step_occupancy="ignore_frame", l2_masked=True,
        prefix_mean="float32",
        notes="1.1 (GT cache v4): every future vehicle box counts, with or without points "
              "(occ_filter_by_valid_flag=False); 1.0 kept boxes with >= 1 lidar point",
    ),
    "bevplanner": PlanningProtocol(
        name="bevplanner", version="1.3",
        reference="NVlabs/BEV-Planner@01c28d6: mmdet3d/models/fbbev/planner_head/metric_stp3.py, "
                  "planner_head/naive_planner.py, datasets/pipelines/loading.py (LoadFutBoxInfo, LoadVectorMap), "
                  "datasets/vector_map.py",
        col_convention="any_up_to_t", forward_offset=0.5 + 0.985793, yaw_rule="bevplanner_segment",
        offset_along_yaw=True, grid_res=0.1, grid_axes="row=+y,col=+x", label_rounding="trunc",
        point_lookup="bevplanner", accumulator="per_sample",
        col_convention_overrides=(("obj_col_plus", "avg_up_to_t"),),
        obstacles="vehicle", obstacle_points="lidar+radar",
        lidar_to_grid_frame="ego_axes: per sample with lidar2ego (R, t): waypoints (pred and GT) "
                            "p_e = (R[:2,:2]^T)^-1 p (lidar displacements, no translation); boxes centre R c + t, "
                            "heading mapped like waypoints; lidar-frame boundaries Rot(heading) p + t_xy; "
                            "ego-frame boundaries as given. lidar2ego=None: nominal calibration, trajectories "
                            "(x_e, y_e) = (y_lidar, -x_lidar), boxes and boundaries (y_lidar + 0.985793, -x_lidar)",
        obstacle_forward_shift=0.985793,
        notes="road-boundary intersection = obj_box_col_plus (max over horizon, GT-overlap steps excluded); "
              "1.1: boxes and boundaries are placed on BEV-Planner's rear-axle-centred grid (lidar 0.985793 m "
              "ahead of the grid origin) while trajectories stay lidar displacements, as in the reference "
              "(1.0 drew the boxes lidar-centred, 0.985793 m too far back relative to the footprint); "
              "1.2: each sample's own LIDAR_TOP calibration (lidar2ego, from the GT cache in ddeval score) "
              "instead of the nominal one, and L2 in the ego axes; ddeval score draws BEV-Planner's own road "
              "boundaries (GT cache v3 bevplanner_boundary_*: ego frame, 102.4 x 50 m ROI, 20 points per "
              "line) instead of SparseDrive's map_annos boundaries (lidar frame, 30 x 60 m, raw vertices); "
              "1.3 (GT cache v4): future vehicle boxes with lidar + radar points > 0 (create_data_bev_planner.py "
              "get_gt) instead of >= 1 lidar point, so radar-only vehicles count",
    ),
}


def get_protocol(protocol: "str | PlanningProtocol") -> PlanningProtocol:
    """Return the card for a name (or the card itself); unknown names list the available ones."""
    if isinstance(protocol, PlanningProtocol):
        return protocol
    if protocol not in PROTOCOLS:
        raise InputError("planning protocol", f"one of {sorted(PROTOCOLS)} or a PlanningProtocol card",
                         repr(protocol))
    return PROTOCOLS[protocol]


def detection_class(name: str) -> str:
    """A nuScenes category ("vehicle.car") or detection name ("car") -> its detection class via
    :data:`CATEGORY_TO_CLASS`; categories outside the 14 mapped ones keep their raw name."""
    return CATEGORY_TO_CLASS.get(name, name)


def _is_stp3_obstacle(name: str) -> bool:
    """ST-P3's category test (``'vehicle' in category_name`` -> segmentation, ``'human' in`` -> pedestrian) on a
    raw category or on a mapped detection name (the GT cache stores mapped names for the 14 mapped categories)."""
    return detection_class(name) in VEHICLE_CLASSES + HUMAN_CLASSES or "vehicle" in name or "human" in name


def _counts(values: Optional[np.ndarray], m: int, what: str) -> Optional[np.ndarray]:
    """Optional per-box integer array as an (m,) array, or InputError naming ``what``."""
    if values is None:
        return None
    arr = np.asarray(values).reshape(-1)
    if len(arr) != m:
        raise InputError(f"select_obstacles {what}", f"{m} values (one per box)", f"{len(arr)}")
    return arr


def select_obstacles(protocol: "str | PlanningProtocol", boxes: np.ndarray, names: Sequence[str],
                     num_lidar_pts: Optional[np.ndarray] = None, num_radar_pts: Optional[np.ndarray] = None,
                     instances: Optional[np.ndarray] = None,
                     seen: Optional[np.ndarray] = None) -> np.ndarray:
    """Apply a protocol's obstacle selection rule to one frame's boxes.

    Args:
        protocol: protocol name or card.
        boxes: (M, 7) [x, y, z, l, w, h, yaw], lidar frame, metres / radians. For ``vad`` these are the *current*
            agents (the rule is applied before they are moved along their GT futures).
        names: M class names, nuScenes categories ("vehicle.car") or detection names ("car").
        num_lidar_pts, num_radar_pts: optional (M,) point counts for the card's ``obstacle_points`` rule
            (``sparsedrive``, ``vad``: lidar > 0; ``bevplanner``: lidar + radar > 0; ``stp3``, ``uniad``: none).
            Leave both out when the boxes already passed the rule; ``bevplanner`` needs both or neither.
        instances: optional (M,) instance ids of the boxes, with ``seen`` (any shape) the ids that the card's
            ``obstacle_history`` rule admits (``stp3``: :func:`seen_instances` of the sample's keyframe and its 2
            earlier ones). ``seen=None`` skips the rule (the caller applied it).

    Returns:
        (M,) bool mask of the boxes that are obstacles under this protocol.
    """
    card = get_protocol(protocol)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    m = len(boxes)
    if len(names) != m:
        raise InputError("select_obstacles names", f"{m} names (one per box)", f"{len(names)}")
    lidar = _counts(num_lidar_pts, m, "num_lidar_pts")
    radar = _counts(num_radar_pts, m, "num_radar_pts")
    ids = _counts(instances, m, "instances")
    if card.obstacle_points not in POINT_RULES:
        raise InputError(f"planning protocol card {card.name!r}: obstacle_points", f"one of {list(POINT_RULES)}",
                         repr(card.obstacle_points))
    if card.obstacle_history not in ("none", "seen"):
        raise InputError(f"planning protocol card {card.name!r}: obstacle_history", '"none" or "seen"',
                         repr(card.obstacle_history))
    keep = class_rule(card, boxes, names)
    if card.obstacle_points == "lidar" and lidar is not None:
        keep &= lidar > 0
    if card.obstacle_points == "lidar+radar" and (lidar is not None or radar is not None):
        if lidar is None or radar is None:
            raise InputError(f"select_obstacles ({card.name})", "both num_lidar_pts and num_radar_pts (its "
                             "obstacles have lidar + radar points > 0)", "only one of them",
                             "pass both, or neither for boxes already filtered")
        keep &= (lidar + radar) > 0
    if card.obstacle_history == "seen" and seen is not None:
        if ids is None:
            raise InputError(f"select_obstacles ({card.name})", "instances with seen (its future obstacles are "
                             "the instances seen in the past frames)", "seen without instances")
        keep &= np.isin(ids, np.asarray(seen).reshape(-1))
    return keep


def class_rule(card: PlanningProtocol, boxes: np.ndarray, names: Sequence[str]) -> np.ndarray:
    """(M,) bool: the card's ``obstacles`` class (and, for ``vad_current_agents``, range) rule on boxes (M, 7)
    with names (M,); each distinct name is classified once."""
    inverse, uniq = pd.factorize(np.asarray(names, dtype=str).reshape(-1))
    short = np.array([detection_class(str(n)) for n in uniq], dtype=object)
    rule = card.obstacles
    if rule == "all":
        return np.ones(len(boxes), dtype=bool)
    if rule == "vehicle+human":
        return np.array([_is_stp3_obstacle(str(n)) for n in uniq], dtype=bool)[inverse].reshape(-1)
    if rule == "vehicle":
        return np.isin(short, VEHICLE_CLASSES)[inverse].reshape(-1)
    if rule == "vad_current_agents":
        # CustomObjectRangeFilter (strict inequalities, mmdet3d in_range_bev) with |x| < 15 m, |y| < 30 m,
        # CustomObjectNameFilter (a detection class), then the vehicle + human category indices only.
        in_range = (boxes[:, 0] > -15.0) & (boxes[:, 0] < 15.0) & (boxes[:, 1] > -30.0) & (boxes[:, 1] < 30.0)
        return in_range & np.isin(short, VEHICLE_CLASSES + HUMAN_CLASSES)[inverse].reshape(-1)
    raise InputError(f"planning protocol card {card.name!r}: obstacles",
                     '"all", "vehicle+human", "vehicle" or "vad_current_agents"', repr(rule))


def seen_instances(protocol: "str | PlanningProtocol", names: Sequence[str], instances: np.ndarray,
                   visibility: np.ndarray) -> np.ndarray:
    """Instance ids that a ``obstacle_history="seen"`` card (``stp3``) admits as future obstacles.

    ST-P3 draws a future box only if its instance entered the instance map in the past / present frames: an
    annotation of those frames with visibility bin != 1 (``FILTER_INVISIBLE_VEHICLES``, applied to every
    category) whose category contains "vehicle" or "human".

    Args:
        protocol: protocol name or card (its class rule decides "vehicle or human").
        names: K names of the annotations of the sample's keyframe and its earlier ones (any order).
        instances: (K,) int instance ids; visibility: (K,) int nuScenes visibility bins 1..4 (1 = 0-40 %).

    Returns:
        (S,) sorted unique instance ids.
    """
    card = get_protocol(protocol)
    k = len(names)
    if instances is None or visibility is None:
        raise InputError("seen_instances", "instance ids and visibility bins of the past annotations", "None")
    ids = _counts(instances, k, "instances")
    vis = _counts(visibility, k, "visibility")
    keep = class_rule(card, np.zeros((k, 7)), names) & (vis != 1)
    return np.unique(ids[keep]).astype(np.int64)
