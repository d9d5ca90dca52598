"""`ddeval visualize`: pictures and videos of a predictions file (BEV from the GT cache alone; CAM_FRONT and the
six-camera mosaic with a dataroot), or, without ``--pred``, the preview of one keyframe of a dataroot.

Files written under ``--out`` (nothing is replaced without ``--overwrite``; every file is written under a temporary
name and renamed): ``NN_<token>_bev.png`` per selected sample (NN = its place in the selection: rank for
``--worst`` / ``--best``, time order for ``--scene``), with a dataroot also ``NN_<token>_cam_front.png`` and
``NN_<token>_cameras.png``; ``<scene>.mp4`` (or ``.gif``) with ``--scene S --video``; ``selection.json``: the
selection, the protocol and each sample's L2 per step (m) and colliding steps, as `ddeval score` computes them.
"""
from __future__ import annotations

import argparse
import logging
import os
from typing import Any, Dict, List, Optional

import numpy as np

from ddeval.argtypes import check_output_folder, non_negative_int, positive_float, positive_int
from ddeval.data.gt_cache import GTCache, load_gt_cache
from ddeval.errors import InputError, OutputExistsError
from ddeval.eval.predictions import load_predictions
from ddeval.fileio import atomic_write_json
from ddeval.viz import selection
from ddeval.viz.sample_view import SampleView, sample_view

log = logging.getLogger(__name__)
DEFAULT_PROTOCOL = "sparsedrive"


# ------------------------------------------------------------------------------------------------ inputs
def load_inputs(args: argparse.Namespace) -> tuple:
    """(GT cache, predictions restricted to the cache split) of ``--gt`` / ``--split`` / ``--pred``."""
    cache = load_gt_cache(args.gt, args.split)
    preds = load_predictions(args.pred, expected_tokens=cache.tokens, allow_missing=True)
    if "planning" not in preds.tasks:
        raise InputError(args.pred, "a predictions file with plans (meta.tasks with 'planning')",
                         f"tasks {preds.tasks}", "visualize a planner's file")
    return cache, preds


def plan_anchors(path: Optional[str]) -> Optional[np.ndarray]:
    """(3, K, 6, 2) plan anchors of ``--anchors`` (an `ddeval kmeans --kind plan` file), or None."""
    if path is None:
        return None
    from ddeval.anchors.io import load_anchors

    return load_anchors(path, expect_kind="plan").anchors


def open_dataroot(args: argparse.Namespace, cache: GTCache):
    """The devkit ``NuScenes`` of ``--dataroot`` (version: ``--version``, else the one the cache records), checked
    to hold camera images; None without ``--dataroot``."""
    if args.dataroot is None:
        return None
    version = args.version or (cache.meta.get("source") or {}).get("version") or "v1.0-mini"
    if not os.path.isdir(os.path.join(args.dataroot, version)):
        raise InputError(f"--dataroot {args.dataroot}", f"a nuScenes folder with {version}/ tables",
                         "no such folder", "pass the dataset the GT cache was made from (and --version)")
    from nuscenes.nuscenes import NuScenes

    return NuScenes(version=version, dataroot=args.dataroot, verbose=False)


def check_images(nusc, tokens: List[str], dataroot: str) -> None:
    """One-line error when a selected sample is not in the dataroot or its CAM_FRONT image is missing."""
    known = nusc._token2ind["sample"]
    for token in tokens:
        if token not in known:
            raise InputError(f"--dataroot {dataroot}", "the dataset the predictions were made on",
                             f"no sample {token!r}", "pass the dataroot of the GT cache, or leave --dataroot out")
        path = nusc.get_sample_data_path(nusc.get("sample", token)["data"]["CAM_FRONT"])
        if not os.path.isfile(path):
            raise InputError(f"--dataroot {dataroot}", "camera images (CAM_FRONT ...)", f"no file {path}",
                             "use a dataroot with images, or leave --dataroot out for the BEV alone")


# ------------------------------------------------------------------------------------------------ outputs
def planned_files(out: str, tokens: List[str], cameras: bool, video: Optional[str], pictures: bool = True
                  ) -> Dict[str, List[str]]:
    """{token: its picture paths (none when ``pictures`` is False)} plus ``"_video"`` and ``"_index"``: every file
    this run writes."""
    files: Dict[str, List[str]] = {}
    width = max(2, len(str(len(tokens))))
    for n, token in enumerate(tokens, 1):
        stem = os.path.join(out, f"{n:0{width}d}_{token}")
        files[token] = [f"{stem}_bev.png"] + ([f"{stem}_cam_front.png", f"{stem}_cameras.png"] if cameras else [])
        files[token] = files[token] if pictures else []
    files["_video"] = [video] if video else []
    files["_index"] = [os.path.join(out, "selection.json")]
    return files


def check_overwrite(files: Dict[str, List[str]], overwrite: bool) -> None:
    """OutputExistsError for the first planned file that exists, unless ``overwrite``."""
    if overwrite:
        return
    for paths in files.values():
        for path in paths:
            if os.path.exists(path):
                raise OutputExistsError(path)


def selection_record(args: argparse.Namespace, card, tokens: List[str], scores: Dict[str, selection.SampleScore],
                     files: Dict[str, List[str]]) -> Dict[str, Any]:
    """selection.json: what was selected, under which protocol, each sample's scores and files."""
    samples = []
    for token in tokens:
        s = scores.get(token)
        samples.append({"token": token, "files": [os.path.basename(p) for p in files[token]],
                        "evaluated": bool(s is not None and s.l2 is not None),
                        "L2_per_step_m": None if s is None or s.l2 is None else [float(v) for v in s.l2],
                        "collides_per_step": None if s is None or s.collides is None else s.collides.tolist(),
                        "skip_reason": "" if s is None else s.skip_reason})
    how = {"token": args.token, "scene": args.scene, "worst": args.worst, "best": args.best,
           "by": args.by if (args.worst is not None) else None}
    return {"predictions": os.path.abspath(args.pred), "gt": os.path.abspath(args.gt), "split": args.split,
            "protocol": card.name, "protocol_version": card.version, "collision_key": card.reported_col_key,
            "selection": {k: v for k, v in how.items() if v is not None}, "samples": samples,
            "video": os.path.basename(files["_video"][0]) if files["_video"] else None}


# ------------------------------------------------------------------------------------------------ drawing
def draw_sample(view: SampleView, paths: List[str], nusc, dpi: int) -> None:
    """The BEV (and with a dataroot CAM_FRONT and the mosaic) of one sample, to ``paths``."""
    from ddeval.viz.bev import bev_figure, title_of
    from ddeval.viz.cameras import front_camera_figure, mosaic_figure, save_figure

    save_figure(bev_figure(view), paths[0], dpi)
    if nusc is not None:
        gt = view.gt.ego_fut[view.gt.ego_fut_mask]
        fig = front_camera_figure(nusc, view.gt.token, view.pred.plan, view.pred.candidates, view.pred.scores, gt,
                                  title=title_of(view).replace("\n", "  |  "))
        save_figure(fig, paths[1], dpi)
        save_figure(mosaic_figure(nusc, view.gt.token), paths[2], max(40, dpi * 2 // 3))


def video_frame(view: SampleView, nusc, dpi: int) -> np.ndarray:
    """One video frame: the BEV, with a dataroot CAM_FRONT beside it; (H, W, 3) uint8."""
    from ddeval.viz.bev import bev_figure, title_of
    from ddeval.viz.cameras import figure_pixels, front_camera_figure, side_by_side

    bev = figure_pixels(bev_figure(view, size=5.0), dpi)
    if nusc is None:
        return bev
    gt = view.gt.ego_fut[view.gt.ego_fut_mask]
    cam = figure_pixels(front_camera_figure(nusc, view.gt.token, view.pred.plan, view.pred.candidates,
                                            view.pred.scores, gt, title=title_of(view).split("\n")[-1]), dpi)
    return side_by_side([bev, cam])


def write_scene_video(views: List[SampleView], path: str, nusc, args: argparse.Namespace, fmt: str) -> str:
    """Every keyframe's frame (progress bar), then the video file in ``fmt`` (resolved: mp4 or gif)."""
    from tqdm import tqdm

    from ddeval.viz.video import write_video

    frames = [video_frame(v, nusc, args.video_dpi)
              for v in tqdm(views, desc=f"video {os.path.basename(path)}", unit="frame", disable=args.quiet)]
    return write_video(path, frames, args.fps, fmt)


def resolve_video_format(fmt: str) -> str:
    """``auto`` -> mp4 when imageio-ffmpeg is installed, else gif (and say so); other values are checked."""
    from ddeval.viz.video import check_video_format

    if fmt != "auto":
        check_video_format(fmt)
        return fmt
    try:
        check_video_format("mp4")
        return "mp4"
    except InputError:
        log.warning("imageio-ffmpeg is not installed: writing a GIF (pip install 'ddeval[video]' for MP4)")
        return "gif"


def visualize_predictions(args: argparse.Namespace) -> Dict[str, Any]:
    """The whole ``--pred`` route; returns the selection record (also written to selection.json)."""
    card = selection.check_protocol(args.protocol)
    if args.video and args.scene is None:
        raise InputError("--video", "--scene S (a video shows a scene's keyframes)", "another selection",
                         "add --scene NAME")
    selection.check_one_selection(args.token, args.scene, args.worst, args.best)
    check_output_folder(args.out, "--out")
    fmt = resolve_video_format(args.video_format) if args.video else None
    cache, preds = load_inputs(args)
    anchors = plan_anchors(args.anchors)
    result = selection.planning_scores(preds, cache, card)
    scores = selection.sample_scores(result)
    tokens = selection.select(cache, preds, scores, args.token, args.scene, args.worst, args.best, args.by)
    nusc = open_dataroot(args, cache)
    if nusc is not None:
        check_images(nusc, tokens, args.dataroot)
    video = os.path.join(args.out, f"{cache[tokens[0]].scene_name}.{fmt}") if fmt else None
    files = planned_files(args.out, tokens, nusc is not None, video, pictures=not (video and args.no_pictures))
    check_overwrite(files, args.overwrite)
    os.makedirs(args.out, exist_ok=True)
    views = [sample_view(cache, t, preds.results[t], selection.score_of(scores, t), card.name,
                         card.reported_col_key, anchors) for t in tokens]
    for view in views:
        if files[view.gt.token]:
            draw_sample(view, files[view.gt.token], nusc, args.dpi)
    if video:
        write_scene_video(views, video, nusc, args, fmt)
    record = selection_record(args, card, tokens, scores, files)
    atomic_write_json(files["_index"][0], record, indent=2)
    return record


# ------------------------------------------------------------------------------------------------ command
def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``ddeval visualize``."""
    from ddeval.metrics.planning import PROTOCOLS

    p.add_argument("--pred", default=None, help="predictions file (docs/predictions.md); without it: the preview "
                   "of one keyframe of --dataroot (cameras.png, bev.png)")
    p.add_argument("--gt", default=None, help="with --pred: the folder `ddeval create-data` wrote (gt_cache/)")
    p.add_argument("--split", default="val", help="GT cache split of the predictions")
    p.add_argument("--dataroot", default=None, help="nuScenes folder with camera images: adds CAM_FRONT and the "
                   "six-camera mosaic (without --pred: the dataroot to preview)")
    p.add_argument("--version", default=None, help="dataset version (default: the GT cache's, else v1.0-mini)")
    p.add_argument("--token", default=None, help="draw this sample")
    p.add_argument("--scene", default=None, help="draw every predicted keyframe of this scene (name or token)")
    p.add_argument("--worst", type=positive_int, default=None, metavar="K",
                   help="draw the K samples the protocol scores worst (--by)")
    p.add_argument("--best", type=positive_int, default=None, metavar="K",
                   help="draw the K samples the protocol scores best (fewest colliding steps, then lowest mean L2)")
    p.add_argument("--by", default="l2", choices=list(selection.RANK_KEYS),
                   help="--worst ranking: mean L2 over the 6 steps, or colliding steps (then mean L2)")
    p.add_argument("--protocol", default=DEFAULT_PROTOCOL, help=f"scoring protocol, one of {sorted(PROTOCOLS)}")
    p.add_argument("--anchors", default=None, help="plan anchors (`ddeval kmeans --kind plan`) drawn faint")
    p.add_argument("--video", action="store_true", help="with --scene: also a video of its keyframes")
    p.add_argument("--video-format", default="auto", choices=["auto", "mp4", "gif"],
                   help="auto: mp4 when imageio-ffmpeg is installed (the `video` extra), else gif")
    p.add_argument("--fps", type=positive_float, default=2.0, help="video frames per second (keyframes are 2 Hz)")
    p.add_argument("--no-pictures", action="store_true", help="with --video: the video alone, no PNG per sample")
    p.add_argument("--dpi", type=positive_int, default=90, help="resolution of the PNGs")
    p.add_argument("--video-dpi", type=positive_int, default=60, help="resolution of the video frames")
    p.add_argument("--sample-index", type=non_negative_int, default=0,
                   help="without --pred: keyframe of --scene (0 = first)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--overwrite", action="store_true", help="replace files already in --out")


def run(args: argparse.Namespace) -> int:
    """``ddeval visualize``."""
    if args.pred is None:
        from ddeval.viz.preview import run_preview

        for flag, value in (("--gt", args.gt), ("--token", args.token), ("--worst", args.worst),
                            ("--best", args.best), ("--video", args.video or None)):
            if value is not None:
                raise InputError(flag, "--pred PRED.json with it", "no --pred",
                                 "pass the predictions file (or drop the option for a dataroot preview)")
        return run_preview(args)
    if args.gt is None:
        raise InputError("--pred", "--gt INFOS_DIR with it (the GT cache the file is scored against)", "no --gt",
                         "add --gt, the folder `ddeval create-data` wrote")
    record = visualize_predictions(args)
    for sample in record["samples"]:
        for name in sample["files"]:
            print(os.path.join(args.out, name))
    if record["video"]:
        print(os.path.join(args.out, record["video"]))
    print(os.path.join(args.out, "selection.json"))
    return 0
