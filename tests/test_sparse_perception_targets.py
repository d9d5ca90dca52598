"""Hungarian targets (boxes, polylines with permutations), losses and decoding."""
from __future__ import annotations

import itertools
import math

import torch

from ddeval_plugins.sparse_perception import (BoxTarget, PolylineTarget, decode_detections, decode_map,
                                              detection_loss, focal_cost, map_loss, polyline_permutations,
                                              sigmoid_focal_loss, to_nuscenes_boxes)
from ddeval_plugins.sparse_perception.box3d import encode_box_target


def _state(x, y, yaw=0.0, size=(4.0, 2.0, 1.5)):
    s = [math.log(v) for v in size]
    return [x, y, 0.0, *s, math.sin(yaw), math.cos(yaw), 0.0, 0.0]


def test_box_hungarian_hand_case():
    # pred 0 sits on GT 1 (pedestrian), pred 1 on GT 0 (car), pred 2 is far; the optimum swaps the orders.
    pred = torch.tensor([[_state(5, 5), _state(0, 10), _state(40, 40)]])
    cls = torch.full((1, 3, 10), -4.0)
    cls[0, 0, 8], cls[0, 1, 0] = 2.0, 2.0
    gt_boxes = [torch.tensor([[0.0, 10, 0, 4, 2, 1.5, 0, 0, 0], [5.0, 5, 0, 4, 2, 1.5, 0, 0, 0]])]
    cls_t, box_t, w, idx = BoxTarget().sample(cls, pred, [torch.tensor([0, 8])], gt_boxes)
    assert cls_t.tolist() == [[8, 0, 10]]
    torch.testing.assert_close(box_t[0, :2], pred[0, :2])
    assert torch.equal(w[0, 2], torch.zeros(10)) and torch.equal(w[0, 0], torch.ones(10))


def test_box_cost_terms_and_optimality():
    g = torch.Generator().manual_seed(0)
    target = BoxTarget()
    cls, pred = torch.randn(4, 10, generator=g), torch.randn(4, 10, generator=g)
    labels, gt = torch.tensor([9, 2, 5]), torch.randn(3, 10, generator=g)
    inst_w = target.instance_weights(labels, gt)
    assert inst_w[0].tolist() == [2, 2, 2, 1, 1, 1, 0, 0, 1, 1] and inst_w[1].tolist() == [1] * 10
    cost = target.cost(cls, pred, labels, gt, inst_w)
    p = torch.sigmoid(cls[1, 2])
    focal = -0.25 * torch.log(p + 1e-12) * (1 - p) ** 2 + 0.75 * torch.log(1 - p + 1e-12) * p ** 2
    box = ((pred[1] - gt[1]).abs() * torch.tensor([2, 2, 2, .5, .5, .5, 0, 0, 0, 0])).sum()
    torch.testing.assert_close(cost[1, 1], 2.0 * focal + 0.25 * box)
    gt_boxes = torch.cat([gt[:, :3], gt[:, 3:6].exp(), torch.atan2(gt[:, 6:7], gt[:, 7:8]), gt[:, 8:]], -1)
    encoded = encode_box_target(gt_boxes)
    _, _, _, idx = target.sample(cls[None], pred[None], [labels], [gt_boxes])
    full = target.cost(cls, pred, labels, encoded, target.instance_weights(labels, encoded))
    best = min(sum(full[p_, j] for j, p_ in enumerate(perm)) for perm in itertools.permutations(range(4), 3))
    got = sum(full[p_, j] for p_, j in zip(*idx[0]))
    torch.testing.assert_close(got, best)


def test_polyline_permutations_closed_and_open():
    sq = torch.tensor([[0.0, 0], [1, 0], [1, 1], [0, 1], [0, 0]])
    perms = polyline_permutations(sq)
    assert perms.shape == (8, 5, 2) and torch.equal(perms[0], sq)
    assert all(torch.equal(p[0], p[-1]) for p in perms)
    assert len({tuple(p.flatten().tolist()) for p in perms}) == 8
    line = torch.tensor([[0.0, 0], [1, 0], [2, 1], [3, 3], [4, 6]])
    perms = polyline_permutations(line)
    assert torch.equal(perms[1], line.flip(0)) and (perms[2:] == 1e5).all()


def test_polyline_matching_picks_the_permutation():
    ring = torch.tensor([[0.0, 0], [4, 0], [4, 4], [0, 4], [0, 0]])
    line = torch.tensor([[-5.0, 10], [-5, 12], [-5, 14], [-5, 16], [-5, 18]])
    gt = [torch.stack([polyline_permutations(ring), polyline_permutations(line)])]
    pred_ring = torch.cat([ring[:-1].flip(0).roll(2, 0), ring[:-1].flip(0).roll(2, 0)[:1]])
    pred = torch.stack([line.flip(0).flatten() + 0.1, torch.zeros(10) + 20, pred_ring.flatten()])[None]
    cls = torch.zeros(1, 3, 3)
    cls_t, pts_t, w, idx = PolylineTarget(num_sample=5).sample(cls, pred, [torch.tensor([2, 1])], gt)
    assert cls_t.tolist() == [[1, 3, 2]]
    torch.testing.assert_close(pts_t[0, 2], pred[0, 2])
    torch.testing.assert_close(pts_t[0, 0], line.flip(0).flatten())
    assert w[0, 1].sum() == 0 and w[0, 0].sum() == 10


def test_focal_loss_by_hand():
    logits, labels = torch.tensor([[0.3, -1.2]]), torch.tensor([1])
    p = torch.sigmoid(logits[0])
    expected = -0.75 * p[0] ** 2 * torch.log(1 - p[0]) - 0.25 * (1 - p[1]) ** 2 * torch.log(p[1])
    torch.testing.assert_close(sigmoid_focal_loss(logits, labels), expected)
    assert focal_cost(logits, labels).shape == (1, 1)


def test_detection_loss_barrier_flip_threshold_and_grads():
    pred = torch.tensor([[_state(1, 2, yaw=math.pi), _state(5, 5), _state(9, 9)]], requires_grad=True)
    cls = torch.full((1, 3, 10), -5.0)
    cls[0, 0, 5], cls[0, 1, 0] = 3.0, 3.0  # pred 2 stays below the 0.05 regression threshold
    quality = torch.zeros(1, 3, 2, requires_grad=True)
    box_t = torch.zeros(1, 3, 10)
    box_t[0, 0] = torch.tensor(_state(1, 2, yaw=0.0))  # a barrier, opposite heading: flipped, no box loss
    box_t[0, 1] = torch.tensor(_state(5, 5))
    box_t[0, 2] = torch.tensor(_state(8, 9))
    cls_t = torch.tensor([[5, 0, 0]])
    out = detection_loss(cls, pred[..., :10], quality, cls_t, box_t, torch.ones(1, 3, 10))
    assert out["box"].abs() < 1e-5  # flip + exact boxes; pred 2 excluded by the threshold
    expected_cns = 2 * math.log(2) / 3  # BCE(logit 0, target exp(-0) = 1) for preds 0, 1; num_pos 3
    torch.testing.assert_close(out["cns"], torch.tensor(expected_cns))
    expected_yns = 2 * (-math.log(0.5) * 0.25) / 3  # Gaussian focal, positives at p = 0.5
    torch.testing.assert_close(out["yns"], torch.tensor(expected_yns))
    sum(out.values()).backward()
    assert torch.isfinite(pred.grad).all() and torch.isfinite(quality.grad).all()


def test_map_loss_values():
    pts = torch.zeros(1, 2, 4, requires_grad=True)
    target = torch.zeros(1, 2, 4)
    target[0, 0] = torch.tensor([3.0, 0, 0, 0])  # normalised difference 0.1 > beta: 0.1 - 0.005
    cls = torch.tensor([[[4.0], [4.0]]])
    out = map_loss(cls, pts, torch.tensor([[0, 1]]), target, torch.ones(1, 2, 4))
    assert math.isclose(out["line"].item(), (3.0 / (30 + 1e-5) - 0.005) / 1 / 2 * 10, rel_tol=1e-4)
    out["line"].backward()
    assert torch.isfinite(pts.grad).all()


def test_decode_detections_and_nuscenes_fields():
    boxes = torch.tensor([[_state(1, 2, yaw=math.pi / 2), _state(3, 4), _state(5, 6)]])
    boxes[0, 0, 8] = 1.0
    cls = torch.tensor([[[2.0, -9.0], [3.0, -9.0], [-9.0, 1.0]]])
    quality = torch.tensor([[[5.0, 0.0], [-5.0, 0.0], [0.0, 0.0]]])
    res = decode_detections(cls, boxes, quality, instance_id=torch.tensor([[7, 8, 9]]), num_output=2)[0]
    assert res["instance_ids"].tolist() == [7, 8] and res["labels_3d"].tolist() == [0, 0]
    torch.testing.assert_close(res["scores_3d"], torch.sigmoid(torch.tensor([2.0, 3.0])) * torch.sigmoid(
        torch.tensor([5.0, -5.0])))
    rec = to_nuscenes_boxes(res, "tok", ("car", "pedestrian"))[0]
    assert all(math.isclose(a, b, rel_tol=1e-6) for a, b in zip(rec["size"], [2.0, 4.0, 1.5]))  # w, l, h
    assert all(math.isclose(a, b, abs_tol=1e-6) for a, b in zip(rec["rotation"], [math.sqrt(.5), 0, 0, math.sqrt(.5)]))
    assert rec["attribute_name"] == "vehicle.moving" and rec["detection_name"] == "car"
    assert set(rec) == {"sample_token", "translation", "size", "rotation", "velocity", "detection_name",
                        "detection_score", "attribute_name"}
    flat = decode_detections(cls, boxes, None, num_output=3)[0]
    assert flat["labels_3d"].tolist() == [0, 0, 1]
    m = decode_map(torch.tensor([[[0.0, 2.0], [1.0, -1.0]]]), torch.arange(8.0).reshape(1, 2, 4), num_output=2)[0]
    assert m["labels"].tolist() == [1, 0] and m["vectors"].shape == (2, 2, 2)
    torch.testing.assert_close(m["vectors"][1], torch.tensor([[4.0, 5.0], [6.0, 7.0]]))
