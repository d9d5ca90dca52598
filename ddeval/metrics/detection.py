"""nuScenes detection metrics (mAP, NDS, TP errors) computed by the devkit's own ``DetectionEval``.

Nothing of the metric is re-implemented: the submission is written to a temporary JSON file and the devkit's
``DetectionEval`` (config ``detection_cvpr_2019`` by default) loads, filters, matches and scores it.

**Evaluating a subset** (one scene, a handful of tokens). The devkit evaluates a whole split. Since 1.2 it also
evaluates a *custom split* read from ``<dataroot>/<version>/splits.json``: it then loads the predictions with
``load_prediction_of_sample_tokens`` and the GT with ``load_gt_of_sample_tokens`` for that split's samples and runs
the unchanged pipeline (``add_center_dist`` -> ``filter_eval_boxes`` -> ``accumulate`` -> ``calc_ap`` / ``calc_tp``).
:class:`TokenSubsetDetectionEval` takes that same route with the token list given directly, so nothing has to be
written into the dataset folder. With the tokens of a predefined split it gives exactly the numbers of
``DetectionEval(eval_set=split)`` (``tests/test_metrics_detection.py`` checks this). As in the devkit, every scored
token must have an entry (possibly an empty list), and a class with no GT box in the subset gets AP 0 and TP errors 1
(so a subset without, e.g., buses has mAP < 1 even for perfect boxes).

Boxes are in the nuScenes submission format (global frame); :func:`lidar_boxes_to_submission` converts lidar-frame
boxes the way SparseDrive's ``output_to_nusc_box`` + ``lidar_nusc_box_to_global`` do.
"""
from __future__ import annotations

import contextlib
import io
import json
import os
import tempfile
from importlib import metadata
from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np

from ddeval.errors import InputError
from ddeval.geometry import quat_from_yaw, quat_multiply, quat_to_matrix
from ddeval.vocab import DEFAULT_ATTRIBUTE

__all__ = ["TokenSubsetDetectionEval", "evaluate_detection", "split_sample_tokens", "lidar_boxes_to_submission",
           "ground_truth_submission", "DEFAULT_ATTRIBUTE"]

_MOVING_VEHICLES = ("car", "construction_vehicle", "bus", "truck", "trailer")


def _devkit_eval_class():
    from nuscenes.eval.detection.evaluate import DetectionEval

    return DetectionEval


class TokenSubsetDetectionEval(_devkit_eval_class()):  # type: ignore[misc]
    """The devkit's ``DetectionEval`` on an explicit list of sample tokens (its custom-split route).

    Same constructor steps as ``DetectionEval.__init__`` for a custom split; only the source of the token list
    differs. ``evaluate`` / ``main`` are the devkit's, unchanged.
    """

    def __init__(self, nusc: Any, config: Any, result_path: str, sample_tokens: Sequence[str], output_dir: str,
                 verbose: bool = False):
        from nuscenes.eval.common.loaders import (add_center_dist, filter_eval_boxes, load_gt_of_sample_tokens,
                                                  load_prediction_of_sample_tokens)
        from nuscenes.eval.detection.data_classes import DetectionBox

        self.nusc, self.result_path, self.output_dir, self.verbose, self.cfg = (nusc, result_path, output_dir,
                                                                                verbose, config)
        self.eval_set = f"<{len(sample_tokens)} sample tokens>"
        self.plot_dir = os.path.join(output_dir, "plots")
        os.makedirs(self.plot_dir, exist_ok=True)
        tokens = list(sample_tokens)
        self.pred_boxes, self.meta = load_prediction_of_sample_tokens(result_path, config.max_boxes_per_sample,
                                                                      DetectionBox, sample_tokens=tokens,
                                                                      verbose=verbose)
        self.gt_boxes = load_gt_of_sample_tokens(nusc, tokens, DetectionBox, verbose=verbose)
        assert set(self.pred_boxes.sample_tokens) == set(self.gt_boxes.sample_tokens)
        self.pred_boxes = add_center_dist(nusc, self.pred_boxes)
        self.gt_boxes = add_center_dist(nusc, self.gt_boxes)
        self.pred_boxes = filter_eval_boxes(nusc, self.pred_boxes, config.class_range, verbose=verbose)
        self.gt_boxes = filter_eval_boxes(nusc, self.gt_boxes, config.class_range, verbose=verbose)
        self.sample_tokens = self.gt_boxes.sample_tokens


def split_sample_tokens(nusc: Any, eval_set: str) -> List[str]:
    """Sample tokens of a predefined devkit split (``val``, ``mini_val``...), in ``nusc.sample`` order."""
    from nuscenes.utils.splits import create_splits_scenes

    splits = create_splits_scenes()
    if eval_set not in splits:
        raise InputError("eval_set", f"one of {sorted(splits)}", repr(eval_set))
    names = set(splits[eval_set])
    scene_name = {s["token"]: s["name"] for s in nusc.scene}
    return [s["token"] for s in nusc.sample if scene_name[s["scene_token"]] in names]


def _devkit_version() -> str:
    try:
        return metadata.version("nuscenes-devkit")
    except metadata.PackageNotFoundError:  # pragma: no cover
        return "unknown"


def evaluate_detection(nusc: Any, detections: Mapping[str, Sequence[Mapping[str, Any]]],
                       sample_tokens: Optional[Sequence[str]] = None, eval_set: Optional[str] = None,
                       config: str = "detection_cvpr_2019", verbose: bool = False,
                       output_dir: Optional[str] = None) -> Dict[str, Any]:
    """nuScenes mAP / NDS of submission boxes over a set of samples, by the devkit.

    Args:
        nusc: a ``nuscenes.nuscenes.NuScenes`` (real or synthetic).
        detections: sample token -> list of submission boxes (global frame; ``sample_token`` optional), e.g.
            ``Predictions.detection_submission()["results"]``.
        sample_tokens: the samples to score; default: those of ``eval_set``; default of both: every token of
            ``detections``.
        eval_set: a predefined split name, used when ``sample_tokens`` is None.
        config: devkit config name.
        verbose: let the devkit print.
        output_dir: keep ``metrics_summary.json`` / ``metrics_details.json`` there (default: a temporary folder).

    Returns:
        The devkit's metrics summary (``mean_ap``, ``nd_score``, ``label_aps``, ``tp_errors``, ...) plus
        ``mAP`` / ``NDS`` aliases and ``protocol``: the card naming the devkit, its version, the config and the
        number of samples.

    Raises:
        InputError: a scored token has no entry in ``detections``.
    """
    from nuscenes.eval.common.config import config_factory

    if sample_tokens is None:
        sample_tokens = split_sample_tokens(nusc, eval_set) if eval_set is not None else list(detections)
    tokens = list(dict.fromkeys(sample_tokens))
    absent = [t for t in tokens if t not in detections]
    if absent:
        raise InputError(f"results[{absent[0]!r}].detection", "a (possibly empty) list for every scored sample",
                         f"missing for {len(absent)} of {len(tokens)} samples",
                         "score only the samples that carry detection results")
    cfg = config_factory(config)
    results = {t: [dict(b, sample_token=t) for b in detections[t]] for t in tokens}
    submission = {"meta": {"use_camera": True, "use_lidar": False, "use_radar": False, "use_map": False,
                           "use_external": False}, "results": results}
    with tempfile.TemporaryDirectory(prefix="ddeval_det_") as tmp:
        out = output_dir or tmp
        os.makedirs(out, exist_ok=True)
        path = os.path.join(tmp, "submission.json")
        with open(path, "w") as f:
            json.dump(submission, f)
        with contextlib.ExitStack() as quiet:
            if not verbose:  # the devkit prints its table and tqdm bars unconditionally
                quiet.enter_context(contextlib.redirect_stdout(io.StringIO()))
                quiet.enter_context(contextlib.redirect_stderr(io.StringIO()))
            ev = TokenSubsetDetectionEval(nusc, cfg, path, tokens, out, verbose=verbose)
            summary = ev.main(plot_examples=0, render_curves=False)
    summary = dict(summary)
    summary.pop("meta", None)
    summary["mAP"], summary["NDS"] = summary["mean_ap"], summary["nd_score"]
    summary["protocol"] = {"name": "nuscenes_detection", "version": "1.0", "config": config,
                           "reference": f"nuscenes-devkit {_devkit_version()} "
                                        "nuscenes.eval.detection.evaluate.DetectionEval (custom-split route)",
                           "num_samples": len(tokens)}
    return summary


# -------------------------------------------------------------------------------------- conversions
def _attributes(names: np.ndarray, speed: np.ndarray) -> List[str]:
    """SparseDrive's attribute rule: moving above 0.2 m/s, per-class defaults otherwise."""
    out = []
    for name, moving in zip(names, speed > 0.2):
        if moving and name in _MOVING_VEHICLES:
            out.append("vehicle.moving")
        elif moving and name in ("bicycle", "motorcycle"):
            out.append("cycle.with_rider")
        elif not moving and name == "pedestrian":
            out.append("pedestrian.standing")
        elif not moving and name == "bus":
            out.append("vehicle.stopped")
        else:
            out.append(DEFAULT_ATTRIBUTE[name])
    return out


def lidar_boxes_to_submission(boxes: np.ndarray, scores: np.ndarray, names: Sequence[str],
                              lidar2ego_translation: Sequence[float], lidar2ego_rotation: Sequence[float],
                              ego2global_translation: Sequence[float], ego2global_rotation: Sequence[float],
                              class_range: Optional[Mapping[str, float]] = None) -> List[Dict[str, Any]]:
    """Lidar-frame boxes -> nuScenes submission boxes (global frame), as SparseDrive formats its detections.

    Args:
        boxes: (N, 9) ``[x, y, z, l, w, h, yaw, vx, vy]``, current LIDAR_TOP frame, geometric centre, l along yaw,
            velocity in m/s in the lidar frame.
        scores: (N,) detection scores.
        names: N detection names.
        lidar2ego_* / ego2global_*: the sample's calibrated-sensor and ego poses (translation, quaternion w x y z).
        class_range: drop boxes whose ego-frame planar distance exceeds ``class_range[name]`` (SparseDrive passes
            the detection config's ranges); None keeps every box.

    Returns:
        List of submission dicts (no ``sample_token``), attributes by SparseDrive's rule.
    """
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 9)
    names = np.asarray(list(names), dtype=object)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    q_box = quat_from_yaw(b[:, 6])
    vel = np.concatenate([b[:, 7:9], np.zeros((len(b), 1))], axis=1)
    r1, t1 = quat_to_matrix(lidar2ego_rotation), np.asarray(lidar2ego_translation, dtype=np.float64)
    r2, t2 = quat_to_matrix(ego2global_rotation), np.asarray(ego2global_translation, dtype=np.float64)
    centre_ego = b[:, :3] @ r1.T + t1
    keep = np.ones(len(b), dtype=bool)
    if class_range is not None:
        keep = np.linalg.norm(centre_ego[:, :2], axis=1) <= np.array([class_range[n] for n in names])
    centre = centre_ego @ r2.T + t2
    quat = quat_multiply(np.asarray(ego2global_rotation, dtype=np.float64),
                         quat_multiply(np.asarray(lidar2ego_rotation, dtype=np.float64), q_box))
    vel_g = vel @ (r2 @ r1).T
    attrs = _attributes(names, np.linalg.norm(vel_g[:, :2], axis=1))
    return [{"translation": centre[i].tolist(), "size": b[i, [4, 3, 5]].tolist(), "rotation": quat[i].tolist(),
             "velocity": vel_g[i, :2].tolist(), "detection_name": str(names[i]),
             "detection_score": float(scores[i]), "attribute_name": attrs[i]}
            for i in np.nonzero(keep)[0]]


def ground_truth_submission(nusc: Any, sample_tokens: Sequence[str], min_points: int = 1,
                            score: float = 1.0) -> Dict[str, List[Dict[str, Any]]]:
    """The GT annotations as submission boxes (an oracle; used by the tests).

    Boxes whose category has no detection name are dropped, and so are boxes with fewer than ``min_points``
    lidar + radar points (the devkit drops those GT boxes, so keeping them would add false positives).
    """
    from nuscenes.eval.detection.utils import category_to_detection_name

    attr_name = {a["token"]: a["name"] for a in nusc.attribute}
    out: Dict[str, List[Dict[str, Any]]] = {}
    for tok in sample_tokens:
        boxes = []
        for ann_tok in nusc.get("sample", tok)["anns"]:
            ann = nusc.get("sample_annotation", ann_tok)
            name = category_to_detection_name(ann["category_name"])
            if name is None or ann["num_lidar_pts"] + ann["num_radar_pts"] < min_points:
                continue
            vel = np.nan_to_num(nusc.box_velocity(ann_tok)[:2]).tolist()
            attr = attr_name[ann["attribute_tokens"][0]] if ann["attribute_tokens"] else ""
            boxes.append({"translation": list(ann["translation"]), "size": list(ann["size"]),
                          "rotation": list(ann["rotation"]), "velocity": vel, "detection_name": name,
                          "detection_score": float(score), "attribute_name": attr})
        out[tok] = boxes
    return out
