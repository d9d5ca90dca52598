"""Frames -> a video file: MP4 (H.264 through imageio's ffmpeg package, the ``video`` extra) or GIF (Pillow).

Frames are (H, W, 3) uint8 RGB arrays, all of one size (a frame of another size is resized to the first's). The file
is written under a temporary name and renamed, so an interrupted run leaves no half video.
"""
from __future__ import annotations

import os
from typing import Iterable, List

import numpy as np

from ddeval.errors import InputError

FORMATS = ("mp4", "gif")
MP4_EXTRA = "pip install 'ddeval[video]' (imageio + imageio-ffmpeg), or --video-format gif"


def check_video_format(fmt: str) -> None:
    """One-line error for a format this machine cannot write (mp4 without imageio-ffmpeg)."""
    if fmt not in FORMATS:
        raise InputError(f"--video-format {fmt}", f"one of {list(FORMATS)}", "an unknown format")
    if fmt == "mp4":
        try:
            import imageio.v2  # noqa: F401
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise InputError("--video-format mp4", "imageio and imageio-ffmpeg installed", "they are missing",
                             MP4_EXTRA) from None


def _even(frame: np.ndarray) -> np.ndarray:
    """The frame cropped to even height and width (H.264's 4:2:0 needs them)."""
    return frame[: frame.shape[0] // 2 * 2, : frame.shape[1] // 2 * 2]


def _same_size(frames: List[np.ndarray]) -> List[np.ndarray]:
    """Every frame resized to the first frame's size."""
    from PIL import Image

    h, w = frames[0].shape[:2]
    return [f if f.shape[:2] == (h, w) else np.asarray(Image.fromarray(f).resize((w, h))) for f in frames]


def write_video(path: str, frames: Iterable[np.ndarray], fps: float, fmt: str) -> str:
    """Write the frames to ``path`` as ``fmt`` ("mp4" or "gif") at ``fps`` frames per second; returns the path."""
    check_video_format(fmt)
    frames = _same_size(list(frames))
    if not frames:
        raise InputError("video", "at least one frame", "none")
    tmp = f"{path}.partial.{fmt}"
    if fmt == "mp4":
        import imageio.v2 as imageio

        with imageio.get_writer(tmp, format="FFMPEG", fps=fps, codec="libx264", quality=6,
                                macro_block_size=2, ffmpeg_log_level="error") as writer:
            for f in frames:
                writer.append_data(_even(f))
    else:
        from PIL import Image

        images = [Image.fromarray(f).convert("P", palette=Image.ADAPTIVE, colors=128) for f in frames]
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:],
                       duration=round(1000 / fps), loop=0, optimize=True)
    os.replace(tmp, path)
    return path
