"""Per-protocol obstacles and sample history from the GT cache, whole split at once (the card's rules, vectorised).

The cache holds every future annotation with its lidar / radar point counts and instance, and the current agents
with their GT futures; a card's ``obstacles`` / ``obstacle_points`` / ``obstacle_history`` rules
(:func:`ddeval.metrics.protocols.select_obstacles`, :func:`~ddeval.metrics.protocols.seen_instances`) pick the
obstacles, and ``min_past_frames`` the samples. Everything is in each sample's own LIDAR_TOP frame.
"""
from __future__ import annotations

from typing import List

import numpy as np

from ddeval.data.gt_cache import GTCache
from ddeval.metrics.planning_geometry import FlatBoxes
from ddeval.metrics.protocols import PlanningProtocol, class_rule, select_obstacles
from ddeval.ranges import expand_ranges
from ddeval.vocab import EGO_STEPS


def past_frames(cache: GTCache) -> np.ndarray:
    """(N,) number of earlier keyframes of the same scene before each cache sample (cache order is time order)."""
    scenes = cache.arrays["scene_token"]
    n = len(scenes)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    start = np.ones(n, dtype=bool)
    start[1:] = scenes[1:] != scenes[:-1]
    first = np.maximum.accumulate(np.where(start, np.arange(n), 0))
    return (np.arange(n) - first).astype(np.int64)


def history_keep(card: PlanningProtocol, past: np.ndarray) -> np.ndarray:
    """(N,) bool: samples with at least the card's ``min_past_frames`` earlier keyframes in their scene."""
    return np.asarray(past) >= card.min_past_frames


def _sample_of_rows(offsets: np.ndarray) -> np.ndarray:
    """CSR offsets (N + 1,) -> (rows,) owner index of every row."""
    return np.repeat(np.arange(len(offsets) - 1), np.diff(offsets))


def seen_pairs(cache: GTCache, card: PlanningProtocol) -> np.ndarray:
    """Sorted unique keys sample * K + instance of the instances that the card's history rule admits for each
    sample (``stp3``): vehicle / human annotations with visibility bin > 1 in the sample's keyframe and its
    ``min_past_frames`` earlier keyframes of the same scene (fewer at a scene start). K = max instance + 1."""
    a = cache.arrays
    off = a["agent_offsets"]
    n = len(cache)
    first = np.arange(n) - np.minimum(past_frames(cache), card.min_past_frames)
    ok = class_rule(card, np.zeros((len(a["agent_names"]), 7)), a["agent_names"]) & (a["agent_visibility"] != 1)
    lo, hi = off[first], off[np.arange(n) + 1]
    counts = hi - lo
    owner, rows = expand_ranges(lo, counts)
    rows, owner = rows[ok[rows]], owner[ok[rows]]
    k = _instance_base(cache)
    return np.unique(owner * k + a["agent_instance"][rows])


def _instance_base(cache: GTCache) -> int:
    """One more than the largest instance id of the cache (agents and future boxes)."""
    a = cache.arrays
    return int(max(a["agent_instance"].max(initial=-1), a["fut_box_instance"].max(initial=-1))) + 1


def _vad_moved_agents(cache: GTCache, card: PlanningProtocol) -> FlatBoxes:
    """VAD's obstacles: the selected current agents moved along their GT futures (step t where the mask is 1).

    Centre and yaw at step t are the GT future centre and the GT future yaw (``agent_fut_yaw``, the future
    annotation's heading in this lidar frame), size and z the current box's.
    """
    a = cache.arrays
    keep = select_obstacles(card, a["agent_boxes"], a["agent_names"], a["agent_num_lidar_pts"],
                            a["agent_num_radar_pts"])
    owner = _sample_of_rows(a["agent_offsets"])
    boxes, samples, steps = [], [], []
    for t in range(EGO_STEPS):
        on = np.nonzero(keep & (a["agent_fut_mask"][:, t] > 0))[0]
        moved = a["agent_boxes"][on].copy()
        moved[:, :2], moved[:, 6] = a["agent_fut"][on, t], a["agent_fut_yaw"][on, t]
        boxes.append(moved)
        samples.append(owner[on])
        steps.append(np.full(len(on), t, dtype=np.int64))
    sample, step = np.concatenate(samples), np.concatenate(steps)
    order = np.argsort(sample * EGO_STEPS + step, kind="stable")  # sample-major, agents in row order
    return FlatBoxes(np.concatenate(boxes)[order], sample[order], step[order], len(cache))


def cache_obstacles(cache: GTCache, card: PlanningProtocol) -> FlatBoxes:
    """Every sample's obstacles under ``card``, as one :class:`FlatBoxes` (lidar frame of each sample).

    ``obstacles="vad_current_agents"``: the current agents moved along their GT futures; otherwise the future
    annotations that pass the card's class, point and history rules. Ego-frame cards (BEV-Planner) take the exact
    lidar-frame heading (``fut_box_heading``) as the yaw column: the reference moves the boxes global -> ego with
    full quaternions, which the per-sample lidar -> ego map of that heading reproduces exactly.
    """
    if card.obstacles == "vad_current_agents":
        return _vad_moved_agents(cache, card)
    a = cache.arrays
    slot = _sample_of_rows(a["fut_box_offsets"])
    sample, step = slot // EGO_STEPS, slot % EGO_STEPS
    keep = select_obstacles(card, a["fut_boxes"], a["fut_box_names"], a["fut_box_num_lidar_pts"],
                            a["fut_box_num_radar_pts"])
    if card.obstacle_history == "seen":
        k = _instance_base(cache)
        keep &= np.isin(sample * k + a["fut_box_instance"], seen_pairs(cache, card))
    boxes = a["fut_boxes"][keep]
    if card.ego_frame:
        boxes[:, 6] = a["fut_box_heading"][keep]
    return FlatBoxes(boxes, sample[keep], step[keep], len(cache))


def obstacle_lists(cache: GTCache, card: PlanningProtocol) -> List[List[np.ndarray]]:
    """:func:`cache_obstacles` as N lists of 6 (M, 7) arrays."""
    return cache_obstacles(cache, card).as_lists(EGO_STEPS)
