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

Boxes are in the nuScenes submission format (global frame); :func:`lidar_boxes_to_submission` (from
:mod:`ddeval.metrics.submission`, which needs no devkit) converts lidar-frame boxes the way SparseDrive's
``output_to_nusc_box`` + ``lidar_nusc_box_to_global`` do.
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
from ddeval.metrics.submission import lidar_boxes_to_submission
from ddeval.vocab import DEFAULT_ATTRIBUTE

__all__ = ["TokenSubsetDetectionEval", "evaluate_detection", "split_sample_tokens", "lidar_boxes_to_submission",
           "ground_truth_submission", "DEFAULT_ATTRIBUTE"]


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
