"""Everything one picture of a sample shows, gathered from the GT cache and the predictions file.

Frame: the sample's current LIDAR_TOP frame, x right, y forward, metres; boxes [x, y, z, l, w, h, yaw] (l along
yaw). Predicted detections are stored in the nuScenes submission format (global frame); they are brought into the
lidar frame by the planar rigid transform fitted to the cache's own correspondences (each GT agent's lidar-frame
and global centre, and the ego origin), exact up to the ego's roll and pitch (a few centimetres at 50 m), so that
no nuScenes tables are needed.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np

from ddeval.data.gt_cache import GTCache, GTSample
from ddeval.eval.predictions import SamplePrediction
from ddeval.geometry import apply_transform, invert_transform, quat_to_matrix
from ddeval.viz.selection import SampleScore


@dataclass(frozen=True)
class SampleView:
    """The arrays of one sample's picture (lidar frame, m).

    Attributes:
        gt: the cache sample (map polylines, current GT boxes, agent futures, GT ego future and mask).
        pred: the prediction (plan (6, 2), candidates (M, 6, 2) and scores (M,) when the file has them).
        score: the sample's scores under the chosen protocol.
        protocol: the protocol's name; col_key: the counter its collision row reports.
        det_boxes: (D, 7) predicted boxes in the lidar frame, or None; det_names (D,), det_scores (D,).
        forecasts: (D, 12, 2) each predicted box's most probable forecast, or None.
        anchors: (K, 6, 2) the plan anchors of the sample's command, or None.
        command: 0 right, 1 left, 2 straight: the planner's when the file has it, else the GT's.
    """

    gt: GTSample
    pred: SamplePrediction
    score: SampleScore
    protocol: str
    col_key: str
    det_boxes: Optional[np.ndarray] = None
    det_names: Optional[List[str]] = None
    det_scores: Optional[np.ndarray] = None
    forecasts: Optional[np.ndarray] = None
    anchors: Optional[np.ndarray] = None
    command: int = 2


def ego_origin_in_lidar(sample: GTSample) -> np.ndarray:
    """(2,) the ego (rear-axle) origin in the lidar frame, from the LIDAR_TOP calibration."""
    return apply_transform(invert_transform(sample.lidar2ego()), np.zeros((1, 3)))[0, :2]


def planar_lidar_to_global(sample: GTSample) -> Optional[Tuple[np.ndarray, np.ndarray]]:
    """(R (2, 2), t (2,)) with global_xy ~= R @ lidar_xy + t, least squares over the GT agents' centres and the ego
    origin (Kabsch in 2-D); None when fewer than two distinct points pin the rotation."""
    src = np.vstack([sample.agent_boxes[:, :2], ego_origin_in_lidar(sample)[None]])
    dst = np.vstack([sample.agent_global_xy, sample.ego_global_xy[None]])
    if len(src) < 2 or np.ptp(src, axis=0).max() < 1.0:
        return None
    sc, dc = src.mean(0), dst.mean(0)
    u, _, vt = np.linalg.svd((src - sc).T @ (dst - dc))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    rot = vt.T @ np.diag([1.0, d]) @ u.T
    return rot, dc - rot @ sc


def detections_in_lidar(detection: List[dict], sample: GTSample
                        ) -> Optional[Tuple[np.ndarray, List[str], np.ndarray]]:
    """Submission boxes (global frame, size w l h) -> ((D, 7) lidar-frame boxes, names, scores), or None when the
    frame fit is impossible."""
    fit = planar_lidar_to_global(sample)
    if fit is None:
        return None
    rot, t = fit
    angle = np.arctan2(rot[1, 0], rot[0, 0])
    boxes = np.zeros((len(detection), 7))
    for i, d in enumerate(detection):
        r = quat_to_matrix(d["rotation"])
        w, length, h = d["size"]
        boxes[i, :2] = rot.T @ (np.asarray(d["translation"][:2]) - t)
        boxes[i, 2] = d["translation"][2]
        boxes[i, 3:6] = (length, w, h)
        boxes[i, 6] = np.arctan2(r[1, 0], r[0, 0]) - angle
    return boxes, [d["detection_name"] for d in detection], np.array([d["detection_score"] for d in detection])


def most_probable_forecasts(pred: SamplePrediction) -> Optional[np.ndarray]:
    """(D, 12, 2) the highest-probability mode of each predicted box's forecast, or None without motion."""
    if pred.motion_trajectories is None or not len(pred.motion_trajectories):
        return None
    best = np.argmax(pred.motion_probabilities, axis=1)
    return pred.motion_trajectories[np.arange(len(best)), best]


def command_anchors(anchors: Optional[np.ndarray], command: int) -> Optional[np.ndarray]:
    """(K, 6, 2) row ``command`` of plan anchors (3, K, 6, 2) [right, left, straight], or None."""
    return None if anchors is None else anchors[command]


def sample_view(cache: GTCache, token: str, pred: SamplePrediction, score: SampleScore, protocol: str,
                col_key: str, plan_anchors: Optional[np.ndarray] = None) -> SampleView:
    """The :class:`SampleView` of ``token``."""
    gt = cache[token]
    command = pred.command if pred.command is not None else gt.command
    det = detections_in_lidar(pred.detection, gt) if pred.detection else None
    return SampleView(gt=gt, pred=pred, score=score, protocol=protocol, col_key=col_key,
                      det_boxes=None if det is None else det[0], det_names=None if det is None else det[1],
                      det_scores=None if det is None else det[2], forecasts=most_probable_forecasts(pred),
                      anchors=command_anchors(plan_anchors, int(command)), command=int(command))

