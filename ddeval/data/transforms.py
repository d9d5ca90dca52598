"""Camera image transforms and the matching camera matrices (spec/data.md §3.3-3.4, spec/model.md §1.1).

The image path reproduces SparseDrive's pipeline step for step, re-derived, not copied:

1. decode the JPEG with OpenCV: **BGR** uint8 (H, W, 3) (:func:`load_image_bgr`);
2. Pillow resize by one factor for both axes with Pillow's default filter for RGB images (antialiased
   **bicubic**), crop the rows/columns of the network input, optional horizontal flip, optional rotation about the
   crop centre (nearest, black fill) (:func:`resize_crop_flip_rotate`); still BGR;
3. (training only) photometric distortion on float32 BGR (:func:`photometric_distortion`);
4. BGR -> RGB, then ``(x - mean) / std`` with the ImageNet statistics on the 0..255 scale (:func:`normalize_image`);
5. HWC -> CHW float32.

Pixel convention: continuous image coordinates, pixel (i, j) covers u in [i, i + 1), v in [j, j + 1); the camera
matrices, the resize (Pillow's pixel-area convention) and the flip (u -> crop_w - u) all agree with it.

`projection_mat` = A @ K4 @ lidar2cam maps homogeneous lidar points [x, y, z, 1] to [u d, v d, d, 1] in pixels of
the augmented network input, d = depth along the optical axis (metres). A is the 4 x 4 image-augmentation matrix
(:meth:`ImageAug.matrix`), K4 the 3 x 3 intrinsic padded to 4 x 4, lidar2cam the inverse of the stored
``sensor2lidar`` pose.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, Mapping, Optional, Sequence, Tuple

import cv2
import numpy as np
from PIL import Image

from ddeval.errors import InputError

#: ImageNet statistics, RGB order, 0..255 scale.
IMAGENET_MEAN: Tuple[float, float, float] = (123.675, 116.28, 103.53)
IMAGENET_STD: Tuple[float, float, float] = (58.395, 57.12, 57.375)
#: nuScenes camera image size (W, H) and the reference network input (W, H).
NUSCENES_IMAGE_WH: Tuple[int, int] = (1600, 900)
REFERENCE_INPUT_WH: Tuple[int, int] = (704, 256)
#: Train-time resize range of the reference for 1600 x 900 -> 704 x 256 (test-time factor 0.44).
REFERENCE_RESIZE_LIM: Tuple[float, float] = (0.40, 0.47)
REFERENCE_TEST_RESIZE = 0.44


@dataclass(frozen=True)
class ImageAug:
    """One draw of the image augmentation, shared by the 6 cameras of a sample.

    Attributes:
        resize: scale factor applied to both axes of the source image.
        resize_wh: (W, H) of the resized image, ``(int(W_src * resize), int(H_src * resize))``.
        crop: (x0, y0, x1, y1) pixel box of the resized image kept as the network input (Pillow crop semantics).
        flip: mirror the cropped image left-right.
        rotate_deg: in-image rotation, degrees, counter-clockwise on screen, about the crop centre.
        rotate_3d: rotation of the lidar frame about +z, radians (SparseDrive's BBoxRotation; 0 in the reference).
    """

    resize: float
    resize_wh: Tuple[int, int]
    crop: Tuple[int, int, int, int]
    flip: bool = False
    rotate_deg: float = 0.0
    rotate_3d: float = 0.0

    @property
    def out_wh(self) -> Tuple[int, int]:
        """(W, H) of the augmented image."""
        return (self.crop[2] - self.crop[0], self.crop[3] - self.crop[1])

    def matrix(self) -> np.ndarray:
        """4 x 4 float64 map from source-image pixels [u, v, 1, *] to augmented-image pixels (rows 0..2 act on
        [u d, v d, d]): scale, translate by -crop origin, optional flip u -> crop_w - u, rotation about the crop
        centre (same sense as Pillow's ``rotate``)."""
        a = np.eye(3)
        a[:2, :2] *= self.resize
        a[:2, 2] -= np.asarray(self.crop[:2], dtype=np.float64)
        w, h = self.out_wh
        if self.flip:
            a = np.array([[-1.0, 0.0, w], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]) @ a
        theta = math.radians(self.rotate_deg)
        c, s = math.cos(theta), math.sin(theta)
        rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        centre = np.array([w, h], dtype=np.float64) / 2.0
        rot[:2, 2] = centre - rot[:2, :2] @ centre
        out = np.eye(4)
        out[:3, :3] = rot @ a
        return out

    def to_dict(self) -> dict:
        """Plain-python form (for logs and checkpoints)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "ImageAug":
        return cls(float(d["resize"]), tuple(d["resize_wh"]), tuple(d["crop"]), bool(d.get("flip", False)),
                   float(d.get("rotate_deg", 0.0)), float(d.get("rotate_3d", 0.0)))


@dataclass(frozen=True)
class AugRanges:
    """Where augmentations are drawn from (SparseDrive's ``data_aug_conf``).

    Attributes:
        final_wh: network input (W, H), pixels; (704, 256) in the reference, e.g. (352, 128) for CPU configs.
        src_wh: source camera image (W, H), pixels (1600, 900 for nuScenes).
        resize_lim: train-time resize factor range; None -> the reference (0.40, 0.47) scaled by
            ``test_resize / 0.44`` so that smaller inputs / sources keep the reference's relative range.
        bot_pct_lim: fraction of the resized height cut off at the bottom (range); (0, 0) keeps the bottom rows.
        rot_lim: train-time in-image rotation range, degrees.
        rand_flip: train-time horizontal flip with probability 0.5.
        rot3d_range: train-time lidar-frame rotation range about +z, radians ([0, 0] in the reference).
    """

    final_wh: Tuple[int, int] = REFERENCE_INPUT_WH
    src_wh: Tuple[int, int] = NUSCENES_IMAGE_WH
    resize_lim: Optional[Tuple[float, float]] = None
    bot_pct_lim: Tuple[float, float] = (0.0, 0.0)
    rot_lim: Tuple[float, float] = (-5.4, 5.4)
    rand_flip: bool = True
    rot3d_range: Tuple[float, float] = (0.0, 0.0)

    def test_resize(self) -> float:
        """Test-time factor: the smallest scale at which the resized image covers the input in both axes."""
        (fw, fh), (w, h) = self.final_wh, self.src_wh
        return max(fh / h, fw / w)

    def train_resize_lim(self) -> Tuple[float, float]:
        """The resize range used in training (see ``resize_lim``)."""
        if self.resize_lim is not None:
            return (float(self.resize_lim[0]), float(self.resize_lim[1]))
        k = self.test_resize() / REFERENCE_TEST_RESIZE
        return (REFERENCE_RESIZE_LIM[0] * k, REFERENCE_RESIZE_LIM[1] * k)

    def _crop(self, resize: float, bot_pct: float, crop_x0: int) -> Tuple[Tuple[int, int], Tuple[int, ...]]:
        (fw, fh), (w, h) = self.final_wh, self.src_wh
        new_w, new_h = int(w * resize), int(h * resize)
        y0 = int((1.0 - bot_pct) * new_h) - fh
        return (new_w, new_h), (crop_x0, y0, crop_x0 + fw, y0 + fh)

    def test_aug(self) -> ImageAug:
        """Deterministic test-time augmentation: resize, bottom crop, horizontally centred; no flip/rotation."""
        resize = self.test_resize()
        (fw, _), (w, _) = self.final_wh, self.src_wh
        new_w = int(w * resize)
        resize_wh, crop = self._crop(resize, float(np.mean(self.bot_pct_lim)), int(max(0, new_w - fw) / 2))
        return ImageAug(resize, resize_wh, crop)

    def sample(self, rng: np.random.Generator) -> ImageAug:
        """Draw a train-time augmentation (the reference's order of draws: resize, bottom crop, horizontal crop,
        flip, rotation, 3-D rotation)."""
        resize = float(rng.uniform(*self.train_resize_lim()))
        fw = self.final_wh[0]
        new_w = int(self.src_wh[0] * resize)
        bot_pct = float(rng.uniform(*self.bot_pct_lim))
        crop_x0 = int(rng.uniform(0, max(0, new_w - fw)))
        resize_wh, crop = self._crop(resize, bot_pct, crop_x0)
        flip = bool(self.rand_flip and rng.integers(2))
        rotate = float(rng.uniform(*self.rot_lim))
        rotate_3d = float(rng.uniform(*self.rot3d_range))
        return ImageAug(resize, resize_wh, crop, flip, rotate, rotate_3d)


@dataclass(frozen=True)
class Photometric:
    """Photometric distortion ranges (each step applied with probability 0.5, on float32 BGR 0..255).

    brightness_delta: additive, grey levels. contrast_range / saturation_range: multiplicative. hue_delta: degrees
    on OpenCV's float hue scale (0..360).
    """

    brightness_delta: float = 32.0
    contrast_range: Tuple[float, float] = (0.5, 1.5)
    saturation_range: Tuple[float, float] = (0.5, 1.5)
    hue_delta: float = 18.0


# ------------------------------------------------------------------------------------------------------- images


def load_image_bgr(path: str) -> np.ndarray:
    """Decode an image file with OpenCV ('unchanged'): uint8 (H, W, 3), **BGR**."""
    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"camera image {path}", "a readable JPEG/PNG file", "no such file or not an image",
                         "check the dataroot (DatasetConfig.data_root remaps the paths stored in the infos)")
    if img.ndim != 3 or img.shape[2] != 3:
        raise InputError(f"camera image {path}", "a 3-channel colour image", f"shape {img.shape}")
    return img


def resize_crop_flip_rotate(img: np.ndarray, aug: ImageAug) -> np.ndarray:
    """Apply the geometric part of an augmentation with Pillow, as the reference does.

    Args:
        img: (H, W, 3) image, any channel order; values are cast to uint8 first (the reference casts too).
        aug: the augmentation; ``resize_wh`` is recomputed from the actual image size.

    Returns:
        float32 (crop_h, crop_w, 3), same channel order. Pixels outside the source (crop past an edge, rotation
        corners) are 0.
    """
    h, w = img.shape[:2]
    size = (int(w * aug.resize), int(h * aug.resize))
    pil = Image.fromarray(np.ascontiguousarray(img.astype(np.uint8)))
    pil = pil.resize(size, Image.BICUBIC).crop(tuple(aug.crop))
    if aug.flip:
        pil = pil.transpose(Image.FLIP_LEFT_RIGHT)
    if aug.rotate_deg != 0.0:
        pil = pil.rotate(aug.rotate_deg)
    return np.asarray(pil, dtype=np.float32)


def photometric_distortion(img: np.ndarray, rng: np.random.Generator, cfg: Photometric = Photometric()) -> np.ndarray:
    """Random brightness, contrast (before or after the HSV steps), saturation, hue and channel swap.

    Args:
        img: float32 (H, W, 3) BGR, 0..255 (not modified).
        rng: the source of every random draw (the draw order is fixed, so a seed reproduces the result).

    Returns:
        float32 (H, W, 3) BGR (values may leave 0..255, as in the reference).
    """
    out = np.array(img, dtype=np.float32, copy=True)
    if rng.integers(2):
        out += np.float32(rng.uniform(-cfg.brightness_delta, cfg.brightness_delta))
    contrast_last = int(rng.integers(2)) == 0
    if not contrast_last and rng.integers(2):
        out *= np.float32(rng.uniform(*cfg.contrast_range))
    hsv = cv2.cvtColor(out, cv2.COLOR_BGR2HSV)
    if rng.integers(2):
        hsv[..., 1] *= np.float32(rng.uniform(*cfg.saturation_range))
    if rng.integers(2):
        hue = hsv[..., 0] + np.float32(rng.uniform(-cfg.hue_delta, cfg.hue_delta))
        hue[hue > 360] -= 360
        hue[hue < 0] += 360
        hsv[..., 0] = hue
    out = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)
    if contrast_last and rng.integers(2):
        out *= np.float32(rng.uniform(*cfg.contrast_range))
    if rng.integers(2):
        out = np.ascontiguousarray(out[..., rng.permutation(3)])
    return out


def normalize_image(img: np.ndarray, mean: Sequence[float] = IMAGENET_MEAN, std: Sequence[float] = IMAGENET_STD,
                    to_rgb: bool = True) -> np.ndarray:
    """BGR -> RGB (if ``to_rgb``), then ``(x - mean) * (1 / std)`` per channel; float32 (H, W, 3) -> float32 HWC.

    ``mean`` / ``std`` are in the output (RGB) channel order, 0..255 scale. The arithmetic is OpenCV's on float32
    with float64 scalars, as mmcv's ``imnormalize``.
    """
    out = np.array(img, dtype=np.float32, copy=True)
    if to_rgb:
        cv2.cvtColor(out, cv2.COLOR_BGR2RGB, out)
    mean64 = np.asarray(mean, dtype=np.float64).reshape(1, -1)
    inv_std64 = 1.0 / np.asarray(std, dtype=np.float64).reshape(1, -1)
    cv2.subtract(out, mean64, out)
    cv2.multiply(out, inv_std64, out)
    return out


def hwc_to_chw(img: np.ndarray) -> np.ndarray:
    """(H, W, C) -> contiguous (C, H, W)."""
    return np.ascontiguousarray(np.transpose(img, (2, 0, 1)))


def preprocess_test_image(path: str, ranges: AugRanges = AugRanges(), mean: Sequence[float] = IMAGENET_MEAN,
                          std: Sequence[float] = IMAGENET_STD) -> np.ndarray:
    """The exact test-time preprocessing of one camera image: float32 (3, H_in, W_in), RGB, normalised."""
    img = resize_crop_flip_rotate(load_image_bgr(path), ranges.test_aug())
    return hwc_to_chw(normalize_image(img, mean, std))


# ----------------------------------------------------------------------------------------------- camera matrices


def lidar_to_camera(sensor2lidar_rotation: np.ndarray, sensor2lidar_translation: np.ndarray) -> np.ndarray:
    """4 x 4 float64 lidar -> camera transform, the inverse of the stored camera -> lidar pose (R, t):
    [[R^T, -R^T t], [0, 1]]."""
    r = np.asarray(sensor2lidar_rotation, dtype=np.float64).reshape(3, 3)
    t = np.asarray(sensor2lidar_translation, dtype=np.float64).reshape(3)
    out = np.eye(4)
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t
    return out


def intrinsic_4x4(intrinsic: np.ndarray) -> np.ndarray:
    """3 x 3 camera intrinsic (pixels) in the top-left of a 4 x 4 identity."""
    out = np.eye(4)
    out[:3, :3] = np.asarray(intrinsic, dtype=np.float64).reshape(3, 3)
    return out


def lidar_to_image(cam: Mapping[str, Any]) -> np.ndarray:
    """4 x 4 float64 lidar -> source-image pixels (``K4 @ lidar2cam``) of one ``info['cams'][name]`` entry."""
    return intrinsic_4x4(cam["cam_intrinsic"]) @ lidar_to_camera(cam["sensor2lidar_rotation"],
                                                                cam["sensor2lidar_translation"])


def rotation_3d(angle: float) -> np.ndarray:
    """4 x 4 rotation about +z by ``angle`` radians (counter-clockwise seen from above)."""
    c, s = math.cos(angle), math.sin(angle)
    out = np.eye(4)
    out[:2, :2] = [[c, -s], [s, c]]
    return out


def project_points(projection: np.ndarray, points: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Project lidar points with a 4 x 4 ``projection_mat``.

    Args:
        projection: (4, 4) (or (..., 4, 4) broadcast against the points).
        points: (N, 3) lidar frame, metres.

    Returns:
        uv (..., N, 2) pixels (invalid where depth <= 0) and depth (..., N) metres along the optical axis.
    """
    p = np.asarray(projection, dtype=np.float64)
    pts = np.asarray(points, dtype=np.float64)
    cam = np.einsum("...ij,nj->...ni", p[..., :3, :3], pts) + p[..., None, :3, 3]
    depth = cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = cam[..., :2] / depth[..., None]
    return uv, depth
