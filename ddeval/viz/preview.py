"""Preview pictures of a nuScenes-format dataroot: the six cameras of a keyframe and a bird's-eye view of its map."""
from __future__ import annotations

import argparse
import os
from typing import Optional, Tuple

import numpy as np

from ddeval.argtypes import check_output_folder
from ddeval.data.summary import lidar_poses
from ddeval.errors import InputError, OutputExistsError
from ddeval.geometry import apply_transform

BOX_COLOURS = {"vehicle": "tab:blue", "human": "tab:red", "movable_object": "tab:orange"}


def _atomic_savefig(fig, path: str, dpi: int) -> None:
    tmp = f"{path}.partial.png"
    fig.savefig(tmp, dpi=dpi)
    os.replace(tmp, path)


def camera_mosaic(nusc, sample_token: str, path: str) -> str:
    """The six camera images of one keyframe with their projected annotation boxes, as one PNG (equal tiles of the
    images' aspect, boxes clipped to their image: ``ddeval.viz.cameras.mosaic_figure``)."""
    from ddeval.viz.cameras import mosaic_figure, save_figure

    return save_figure(mosaic_figure(nusc, sample_token), path, dpi=80)


def bev_preview(nusc, scene_token: str, path: str, sample_index: int = 0, radius: float = 60.0,
                dataroot: Optional[str] = None) -> str:
    """Bird's-eye view (current LIDAR_TOP frame, x right, y forward) of the map, the boxes and the ego's drive."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from nuscenes.map_expansion.map_api import NuScenesMap

    scene = nusc.get("scene", scene_token)
    location = nusc.get("log", scene["log_token"])["location"]
    nmap = NuScenesMap(dataroot=dataroot or nusc.dataroot, map_name=location)
    poses = lidar_poses(nusc, scene)
    pose = poses[sample_index]
    to_lidar = np.linalg.inv(pose)
    cx, cy = pose[0, 3], pose[1, 3]

    def draw(xy: np.ndarray, **kw) -> None:
        pts = apply_transform(to_lidar, np.c_[xy, np.zeros(len(xy))])
        ax.plot(pts[:, 0], pts[:, 1], **kw)

    fig, ax = plt.subplots(figsize=(7, 7))
    patch = (cx - radius * 1.5, cy - radius * 1.5, cx + radius * 1.5, cy + radius * 1.5)
    records = nmap.get_records_in_patch(patch, ["road_segment", "ped_crossing", "lane_divider", "road_divider",
                                                "walkway"], mode="intersect")
    for layer, style in (("walkway", dict(color="0.75", lw=0.8)), ("road_segment", dict(color="0.35", lw=1.0)),
                         ("ped_crossing", dict(color="tab:green", lw=1.2))):
        for tok in records[layer]:
            poly = nmap.extract_polygon(nmap.get(layer, tok)["polygon_token"])
            draw(np.asarray(poly.exterior.coords), **style)
    for layer, style in (("lane_divider", dict(color="tab:purple", lw=0.8, ls="--")),
                         ("road_divider", dict(color="gold", lw=1.5))):
        for tok in records[layer]:
            line = nmap.extract_line(nmap.get(layer, tok)["line_token"])
            draw(np.asarray(line.coords), **style)
    sample = nusc.get("sample", _nth_sample(nusc, scene, sample_index))
    _, boxes, _ = nusc.get_sample_data(sample["data"]["LIDAR_TOP"])
    for box in boxes:
        corners = box.bottom_corners()[:2].T
        colour = BOX_COLOURS.get(box.name.split(".")[0], "k")
        ax.fill(corners[:, 0], corners[:, 1], color=colour, alpha=0.7)
    drive = np.array([apply_transform(to_lidar, p[:3, 3]) for p in poses])
    ax.plot(drive[:, 0], drive[:, 1], color="tab:cyan", lw=2, label="ego drive (lidar origin)")
    future = drive[sample_index:sample_index + 7]
    ax.plot(future[:, 0], future[:, 1], "o-", color="tab:red", ms=3, label="ego future 3 s")
    ax.set_xlim(-radius / 2, radius / 2)
    ax.set_ylim(-radius / 2, radius)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, right)")
    ax.set_ylabel("y (m, forward)")
    ax.set_title(f"{scene['name']} ({location}), keyframe {sample_index}, LIDAR_TOP frame", fontsize=9)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    _atomic_savefig(fig, path, dpi=90)
    plt.close(fig)
    return path


def _nth_sample(nusc, scene: dict, n: int) -> str:
    token = scene["first_sample_token"]
    for _ in range(n):
        token = nusc.get("sample", token)["next"] or token
    return token


def preview_keyframe(nusc, scene: dict, sample_index: int, out: str) -> Tuple[str, str]:
    """Both pictures of keyframe ``sample_index`` of ``scene`` (a ``nusc.scene`` record): OUT/cameras.png and
    OUT/bev.png. Returns their paths."""
    os.makedirs(out, exist_ok=True)
    cams = camera_mosaic(nusc, _nth_sample(nusc, scene, sample_index), os.path.join(out, "cameras.png"))
    bev = bev_preview(nusc, scene["token"], os.path.join(out, "bev.png"), sample_index=sample_index)
    return cams, bev


# ------------------------------------------------------------------------------------------- `ddeval visualize`
def run_preview(args: argparse.Namespace) -> int:
    """``ddeval visualize`` without ``--pred``: the camera mosaic and the bird's-eye preview of one keyframe."""
    version = args.version or "v1.0-mini"
    if args.dataroot is None:
        raise InputError("ddeval visualize", "--pred PRED.json --gt INFOS_DIR, or --dataroot D for a preview",
                         "neither", "see `ddeval visualize --help`")
    if not os.path.isdir(os.path.join(args.dataroot, version)):
        raise InputError(f"--dataroot {args.dataroot}", f"a nuScenes folder with {version}/ tables",
                         "no such folder", "pass the nuScenes folder and its --version")
    check_output_folder(args.out, "--out")
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes(version=version, dataroot=args.dataroot, verbose=False)
    scenes = {s["name"]: s for s in nusc.scene}
    if args.scene is not None and args.scene not in scenes:
        raise InputError(f"--scene {args.scene}", f"a scene of {args.dataroot}", "no such scene",
                         f"choose one of {sorted(scenes)[:5]}{' ...' if len(scenes) > 5 else ''}")
    scene = scenes[args.scene] if args.scene else nusc.scene[0]
    targets = [os.path.join(args.out, name) for name in ("cameras.png", "bev.png")]
    existing = [t for t in targets if os.path.exists(t)]
    if existing and not args.overwrite:
        raise OutputExistsError(existing[0])
    for path in preview_keyframe(nusc, scene, min(args.sample_index, scene["nbr_samples"] - 1), args.out):
        print(path)
    return 0
