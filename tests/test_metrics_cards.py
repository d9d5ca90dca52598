"""A protocol card is the whole definition of its protocol: the name changes nothing, and every behavioural field is
read by the code."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from ddeval.eval.score import format_table
from ddeval.metrics.obstacles import history_keep
from ddeval.metrics.planning import PROTOCOLS, evaluate_planning
from ddeval.metrics.protocols import CONVENTIONS, METADATA_FIELDS, PlanningProtocol, seen_instances, select_obstacles

T = 6
NAMES = np.array(["car", "pedestrian", "barrier", "vehicle.emergency.police", "truck", "bicycle"])


def _inputs(n: int = 12, seed: int = 0):
    """Seeded plans, GT, masks (some incomplete), boxes near and far, commands, boundaries, calibrations."""
    rng = np.random.default_rng(seed)
    gt = np.cumsum(np.stack([rng.normal(0, 0.4, (n, T)), rng.uniform(-0.3, 5, (n, T))], -1), 1).astype(np.float32)
    pred = (gt + rng.normal(0, 1.2, gt.shape)).astype(np.float32)
    mask = np.ones((n, T), np.float32)
    mask[::4, 4:] = 0
    boxes = [[np.concatenate([gt[i, t] + rng.normal(0, 3, (6, 2)), np.zeros((6, 1)), rng.uniform(0.5, 5, (6, 1)),
                              rng.uniform(0.5, 2.5, (6, 1)), np.full((6, 1), 1.5), rng.uniform(-3, 3, (6, 1))],
                             1).astype(np.float32) for t in range(T)] for i in range(n)]
    bnd = [[gt[i, :, :] + np.array([2.5, 0.0], np.float32)] for i in range(n)]
    ang = rng.normal(-np.pi / 2, 0.02, n)
    l2e = np.tile(np.eye(4), (n, 1, 1))
    l2e[:, 0, 0], l2e[:, 0, 1], l2e[:, 1, 0], l2e[:, 1, 1] = np.cos(ang), -np.sin(ang), np.sin(ang), np.cos(ang)
    l2e[:, 0, 3] = 0.985793
    return pred, gt, mask, boxes, rng.integers(0, 3, n), bnd, l2e


def _run(card: PlanningProtocol, data, calibrated: bool = False):
    pred, gt, mask, boxes, cmd, bnd, l2e = data
    extra = {"boundaries": bnd, "lidar2ego": l2e if calibrated else None} if card.ego_frame else {}
    return evaluate_planning(pred, gt, mask, boxes, protocol=card, commands=cmd, **extra)


def _numbers(result) -> str:
    doc = result.to_dict()
    del doc["protocol"]
    return json.dumps(doc, sort_keys=True) + result.per_sample.to_csv(index=False)


def _selection(card: PlanningProtocol) -> list:
    rng = np.random.default_rng(1)
    b = np.concatenate([rng.uniform(-20, 20, (6, 2)), np.zeros((6, 1)), np.ones((6, 3)), np.zeros((6, 1))], 1)
    lidar, radar, inst = np.array([0, 3, 1, 0, 2, 0]), np.array([0, 0, 0, 1, 0, 4]), np.arange(6)
    seen = seen_instances(card, NAMES, inst, np.array([4, 1, 4, 4, 2, 3]))
    keep = select_obstacles(card, b, NAMES, lidar, radar, inst, seen)
    return keep.tolist() + seen.tolist() + history_keep(card, np.array([0, 1, 2, 3])).tolist()


@pytest.mark.parametrize("name", sorted(PROTOCOLS))
def test_renamed_card_gives_identical_numbers(name):
    """`dataclasses.replace(card, name="copy_of_x")` (and new metadata) computes exactly what the original does."""
    card = PROTOCOLS[name]
    copy = dataclasses.replace(card, name=f"copy_of_{name}", version="9.9", reference="elsewhere", notes="",
                               obj_col_meaning="?")
    data = _inputs()
    for calibrated in ((False, True) if card.ego_frame else (False,)):
        a, b = _run(card, data, calibrated), _run(copy, data, calibrated)
        assert _numbers(a) == _numbers(b)
        assert a.num_samples == b.num_samples > 0
        assert format_table(a).split("\n", 1)[1] == format_table(b).split("\n", 1)[1]
    assert _selection(card) == _selection(copy)


class _Spy(PlanningProtocol):
    """A card that records which of its fields the code reads (outside ``to_dict``)."""

    reads: set = set()
    recording = [True]

    def __getattribute__(self, key):
        if key in _FIELDS and _Spy.recording[0]:
            _Spy.reads.add(key)
        return object.__getattribute__(self, key)

    def to_dict(self):
        _Spy.recording[0] = False
        try:
            return super().to_dict()
        finally:
            _Spy.recording[0] = True


_FIELDS = {f.name for f in dataclasses.fields(PlanningProtocol)}


def test_every_behavioural_card_field_is_read():
    """Instrumented cards run evaluate_planning (tables in every convention), the obstacle and sample rules and
    the score table: every field but the documented metadata is read for some protocol."""
    _Spy.reads.clear()
    data = _inputs()
    for card in PROTOCOLS.values():
        spy = _Spy(**{f: getattr(card, f) for f in _FIELDS})
        for calibrated in (False, True):
            result = _run(spy, data, calibrated)
            for convention in CONVENTIONS:
                result.table(convention)
            format_table(result)
        _selection(spy)
    assert set(METADATA_FIELDS) <= _FIELDS
    unread = sorted(_FIELDS - _Spy.reads - set(METADATA_FIELDS))
    assert unread == [], f"card fields no code reads: {unread} (read them or list them in METADATA_FIELDS)"


def test_a_field_the_code_ignores_would_be_caught():
    """The instrumentation itself works: a field nothing reads stays out of the recorded set."""
    _Spy.reads.clear()
    spy = _Spy(**{f: getattr(PROTOCOLS["stp3"], f) for f in _FIELDS})
    spy.to_dict()
    assert _Spy.reads == set()
    assert spy.grid_res == 0.5 and "grid_res" in _Spy.reads
