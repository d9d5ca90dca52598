"""Camera pictures: CAM_FRONT with the plan and candidates drawn on the ground, and the six-camera mosaic.

Frames: trajectories come in the keyframe's LIDAR_TOP frame (x right, y forward, metres); each waypoint is put on
the ground (z = 0 of the ego frame at the lidar timestamp), moved through the global frame into the camera's ego
pose and calibration, and projected with the camera intrinsics (pixels, origin top-left). Points behind the camera
or outside the image are not drawn. The mosaic tiles all have the images' own aspect, and every box and line is
clipped to its image.
"""
from __future__ import annotations

import os
from typing import List, Optional, Sequence, Tuple

import numpy as np

from ddeval.geometry import apply_transform, invert_transform, transform_matrix
from ddeval.viz.bev import candidate_colours, matplotlib_pyplot

CAMERA_GRID = (("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"), ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"))
BOX_COLOURS = {"vehicle": "tab:blue", "human": "tab:red", "movable_object": "tab:orange"}
MIN_DEPTH = 1.0  # m in front of the camera


def _pose(nusc, sample_data_token: str) -> Tuple[np.ndarray, np.ndarray]:
    """(sensor -> ego, ego -> global) 4 x 4 of one sample_data record."""
    sd = nusc.get("sample_data", sample_data_token)
    cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    ego = nusc.get("ego_pose", sd["ego_pose_token"])
    return transform_matrix(cs["translation"], cs["rotation"]), transform_matrix(ego["translation"], ego["rotation"])


def lidar_ground_to_pixels(nusc, sample_token: str, channel: str, lidar_xy: np.ndarray
                           ) -> Tuple[np.ndarray, np.ndarray]:
    """(N, 2) lidar-frame waypoints -> ((N, 2) pixels, (N,) bool: in front of the camera and inside the image)."""
    sample = nusc.get("sample", sample_token)
    lidar2ego, ego2global_l = _pose(nusc, sample["data"]["LIDAR_TOP"])
    cam_token = sample["data"][channel]
    cam2ego, ego2global_c = _pose(nusc, cam_token)
    cs = nusc.get("calibrated_sensor", nusc.get("sample_data", cam_token)["calibrated_sensor_token"])
    ego_pts = apply_transform(lidar2ego, np.c_[lidar_xy, np.zeros(len(lidar_xy))])
    ego_pts[:, 2] = 0.0  # on the ground
    lidar_to_cam = invert_transform(cam2ego) @ invert_transform(ego2global_c) @ ego2global_l
    cam = apply_transform(lidar_to_cam, ego_pts)
    uvw = cam @ np.asarray(cs["camera_intrinsic"], dtype=np.float64).T
    depth = cam[:, 2]
    pix = uvw[:, :2] / np.where(depth[:, None] > 1e-6, uvw[:, 2:3], 1.0)
    sd = nusc.get("sample_data", cam_token)
    inside = (depth > MIN_DEPTH) & (pix[:, 0] >= 0) & (pix[:, 0] < sd["width"]) & (pix[:, 1] >= 0) & \
        (pix[:, 1] < sd["height"])
    return pix, inside


def _path_pixels(nusc, sample_token: str, channel: str, traj: np.ndarray) -> Optional[np.ndarray]:
    """Pixels of the trajectory (origin first), cut at the first point that cannot be drawn; None if < 2 remain."""
    pts = np.vstack([np.zeros((1, 2)), traj])
    # the origin is under the car; start the line at the first waypoint the camera sees
    pix, ok = lidar_ground_to_pixels(nusc, sample_token, channel, pts)
    first = int(np.argmax(ok)) if ok.any() else len(ok)
    stop = first + (int(np.argmin(ok[first:])) if not ok[first:].all() else len(ok) - first)
    return pix[first:stop] if stop - first >= 2 else None


def _image_axes(fig, rect: Sequence[float], image) -> object:
    """Axes at ``rect`` (figure fraction) showing ``image`` exactly, clipped to its extent, no frame."""
    ax = fig.add_axes(rect)
    ax.imshow(image)
    h, w = np.asarray(image).shape[:2]
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.axis("off")
    return ax


def front_camera_figure(nusc, sample_token: str, plan: np.ndarray, candidates: Optional[np.ndarray] = None,
                        scores: Optional[np.ndarray] = None, gt: Optional[np.ndarray] = None,
                        title: str = "", width_in: float = 8.0):
    """CAM_FRONT with the GT future (green), the candidates (by score) and the plan (red) drawn on the ground."""
    from PIL import Image

    plt = matplotlib_pyplot()
    sample = nusc.get("sample", sample_token)
    image = Image.open(nusc.get_sample_data_path(sample["data"]["CAM_FRONT"]))
    fig = plt.figure(figsize=(width_in, width_in * image.height / image.width))
    ax = _image_axes(fig, (0, 0, 1, 1), image)
    if candidates is not None and len(candidates):
        colours, _ = candidate_colours(scores, len(candidates))
        for traj, colour in zip(candidates, colours):
            pix = _path_pixels(nusc, sample_token, "CAM_FRONT", traj)
            if pix is not None:
                ax.plot(pix[:, 0], pix[:, 1], color=colour, lw=1.2, alpha=0.8)
    for traj, colour, lw in ((gt, "tab:green", 2.0), (plan, "tab:red", 2.5)):
        pix = None if traj is None else _path_pixels(nusc, sample_token, "CAM_FRONT", traj)
        if pix is not None:
            ax.plot(pix[:, 0], pix[:, 1], "o-", color=colour, lw=lw, ms=3)
    if title:
        ax.text(8, 8, title, color="white", fontsize=8, va="top", bbox=dict(facecolor="black", alpha=0.5, lw=0))
    return fig


def mosaic_figure(nusc, sample_token: str, width_in: float = 15.0):
    """The six cameras of one keyframe (2 x 3 equal tiles of the images' aspect) with their projected annotation
    boxes, each clipped to its image."""
    from PIL import Image

    plt = matplotlib_pyplot()
    sample = nusc.get("sample", sample_token)
    first = nusc.get("sample_data", sample["data"]["CAM_FRONT"])
    aspect = first["height"] / first["width"]
    fig = plt.figure(figsize=(width_in, width_in * 2 * aspect / 3))
    for r, row in enumerate(CAMERA_GRID):
        for c, channel in enumerate(row):
            image_path, boxes, cam_k = nusc.get_sample_data(sample["data"][channel])
            ax = _image_axes(fig, (c / 3, (1 - r) / 2, 1 / 3, 1 / 2), Image.open(image_path))
            for box in boxes:
                colour = BOX_COLOURS.get(box.name.split(".")[0], "white")
                box.render(ax, view=cam_k, normalize=True, colors=(colour, colour, colour), linewidth=1)
            for line in ax.lines:
                line.set_clip_on(True)
            ax.text(6, 6, channel, color="white", fontsize=8, va="top",
                    bbox=dict(facecolor="black", alpha=0.5, lw=0))
    return fig


def save_figure(fig, path: str, dpi: int) -> str:
    """Write ``fig`` to ``path`` atomically (temporary name, then rename) and close it."""
    plt = matplotlib_pyplot()
    tmp = f"{path}.partial.png"
    fig.savefig(tmp, dpi=dpi)
    os.replace(tmp, path)
    plt.close(fig)
    return path


def figure_pixels(fig, dpi: int) -> np.ndarray:
    """(H, W, 3) uint8 RGB of ``fig`` rendered at ``dpi`` (for videos); closes it."""
    import io

    from PIL import Image

    plt = matplotlib_pyplot()
    buf = io.BytesIO()
    fig.savefig(buf, dpi=dpi, format="png")
    plt.close(fig)
    buf.seek(0)
    return np.asarray(Image.open(buf).convert("RGB"))


def side_by_side(images: List[np.ndarray]) -> np.ndarray:
    """Images placed left to right at the height of the first (each resized to it), as one (H, W, 3) uint8."""
    from PIL import Image

    h = images[0].shape[0]
    parts = [im if im.shape[0] == h else
             np.asarray(Image.fromarray(im).resize((round(im.shape[1] * h / im.shape[0]), h))) for im in images]
    return np.concatenate(parts, axis=1)
