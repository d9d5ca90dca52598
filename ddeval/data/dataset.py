"""The torch Dataset over an info file (SparseDrive schema, spec/data.md §1) for training and inference.

One item = one keyframe with its 6 camera images (order FRONT, FRONT_RIGHT, FRONT_LEFT, BACK, BACK_LEFT,
BACK_RIGHT, the insertion order of ``info['cams']``), the camera matrices of the augmented images and, where the
info has them, the targets of :mod:`ddeval.data.targets`. Infos are sorted by timestamp (as the reference), and
every index-based thing (sequences, fut_boxes, result alignment) uses that order.

Test mode (``train=False``): the exact reference preprocessing (spec §3.3), no randomness. Train mode: the image
augmentation is drawn from an ``aug_seed`` (given by :class:`ddeval.data.sampler.SequenceStreamSampler`, constant
along a sequence), the photometric distortion from (aug_seed, index, camera); lidar depth targets are added.

Item fields (shapes per sample; C = 6 cameras, H x W = ``input_wh[::-1]``; frames: "lidar" = the keyframe's
LIDAR_TOP frame, x right, y forward, z up, metres):

=====================  ====================================================================================
img                    float32 (C, 3, H, W), RGB, ImageNet-normalised
projection_mat         float32 (C, 4, 4): lidar [x, y, z, 1] -> [u d, v d, d, 1], pixels of the augmented input
image_wh               float32 (C, 2): (W, H)
cam_intrinsic, focal   float32 (C, 3, 3) intrinsic scaled by the resize factor (crop not applied), (C,) its fx
timestamp              float64 seconds (info µs / 1e6)
T_global, T_global_inv float64 (4, 4): lidar -> global and its inverse (includes the 3-D rotation augmentation)
new_sequence           bool: first frame of a sequence for this slot (reset temporal state)
ego_status             float32 (10,) vehicle frame (accel, rotation rate, velocity, steering)
ego_fut_trajs / masks  float32 (6, 2) absolute waypoints (lidar origin, lidar frame) / (6,)
ego_fut_cmd, command   float32 (3,) one-hot [right, left, straight] / int64 index (derived from the GT future)
gt_bboxes_3d           float32 (M, 9) [x, y, z, l, w, h, yaw, vx, vy] lidar frame (after 55 m / class filters)
gt_labels_3d           int64 (M,); instance_ids int64 (M,) (tracking; ``instance_id`` in the reference)
agent_fut_trajs/masks  float32 (M, 12, 2) absolute positions, lidar frame / (M, 12); agent_fut_offsets raw
gt_map_labels / pts    int64 (K,) / float32 (K, 38, 20, 2) lidar frame, metres
gt_depth               train: list over strides (4, 8, 16) of float32 (C, H / s, W / s), metres, -1 = none
fut_boxes              test: list of <= 6 float64 (M_t, 7), the planning evaluator's future boxes
index, token, scene_token, aug, sampler_step   bookkeeping
=====================  ====================================================================================
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from PIL import Image
from torch.utils.data import Dataset

from ddeval.data.info_file import load_infos
from ddeval.data import targets as T
from ddeval.data.sampler import (SampleKey, SceneSampler, SequenceStreamSampler, scene_ids, scene_starts,
                                 sequence_groups)
from ddeval.data.transforms import (IMAGENET_MEAN, IMAGENET_STD, REFERENCE_INPUT_WH, AugRanges, ImageAug,
                                    Photometric, hwc_to_chw, lidar_to_image, load_image_bgr, normalize_image,
                                    photometric_distortion, resize_crop_flip_rotate, rotation_3d)
from ddeval.errors import InputError
from ddeval.vocab import DETECTION_CLASSES



@dataclass(frozen=True)
class DatasetConfig:
    """Knobs of :class:`NuScenesE2EDataset` (defaults = the reference SparseDrive-S / DiffusionDrive config).

    Images: ``input_wh`` network input (W, H) (e.g. (352, 128) for CPU configs: the same resize / crop logic);
    ``src_wh`` camera image size (None: read from the first image header); ``resize_lim`` (None: reference range
    scaled to the sizes), ``bot_pct_lim``, ``rot_lim`` (deg), ``rand_flip``, ``rot3d_range`` (rad) as
    :class:`ddeval.data.transforms.AugRanges`; ``photometric`` (train only) with ``photometric_cfg``;
    ``mean`` / ``std`` (RGB, 0..255).
    Targets: ``classes``, ``range_m`` (inclusive centre distance), ``with_velocity``; map ``map_sample_num``,
    ``map_permute``; depth (train only) ``with_depth``, ``depth_downsample``, ``min_depth`` / ``max_depth`` (m),
    ``load_dim`` (floats per lidar point); ``with_fut_boxes`` (test only).
    Data: ``with_images`` (False: no image / depth loading, e.g. for target-only passes); ``data_root``: remap the
    stored paths, keeping their part from ``samples/`` or ``sweeps/`` on (None: use them as stored).
    Sequences: ``sequences_split_num`` chunks per scene; ``keep_consistent_seq_aug``: one geometric augmentation
    per sequence (else one per frame).
    """

    input_wh: Tuple[int, int] = REFERENCE_INPUT_WH
    src_wh: Optional[Tuple[int, int]] = None
    resize_lim: Optional[Tuple[float, float]] = None
    bot_pct_lim: Tuple[float, float] = (0.0, 0.0)
    rot_lim: Tuple[float, float] = (-5.4, 5.4)
    rand_flip: bool = True
    rot3d_range: Tuple[float, float] = (0.0, 0.0)
    photometric: bool = True
    photometric_cfg: Photometric = field(default_factory=Photometric)
    mean: Tuple[float, float, float] = IMAGENET_MEAN
    std: Tuple[float, float, float] = IMAGENET_STD
    classes: Tuple[str, ...] = DETECTION_CLASSES
    range_m: float = 55.0
    with_velocity: bool = True
    map_sample_num: int = 20
    map_permute: bool = True
    with_depth: bool = True
    depth_downsample: Tuple[int, ...] = (4, 8, 16)
    min_depth: float = 0.1
    max_depth: float = 60.0
    load_dim: int = 5
    with_fut_boxes: bool = True
    with_images: bool = True
    data_root: Optional[str] = None
    sequences_split_num: int = 2
    keep_consistent_seq_aug: bool = True

    def aug_ranges(self, src_wh: Tuple[int, int]) -> AugRanges:
        """The augmentation ranges for camera images of size ``src_wh`` (W, H)."""
        return AugRanges(tuple(self.input_wh), tuple(src_wh), self.resize_lim, tuple(self.bot_pct_lim),
                         tuple(self.rot_lim), self.rand_flip, tuple(self.rot3d_range))


def _rng(*key: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(k) for k in key])))


class NuScenesE2EDataset(Dataset):
    """Keyframes of an info file as model inputs and targets (see the module docstring for the fields).

    Args:
        infos: path of an info pickle ``{'infos': [...], 'metadata': {...}}`` (trusted input: it is unpickled),
            or a list of info dicts.
        config: the knobs.
        train: augmentation, photometric distortion and depth targets (else the exact test preprocessing).
        seed: base seed for keys given as plain ints in train mode.
    """

    def __init__(self, infos: Union[str, Path, Sequence[Mapping[str, Any]]], config: DatasetConfig = DatasetConfig(),
                 train: bool = False, seed: int = 0):
        if isinstance(infos, (str, Path)):
            self.infos, self.metadata = load_infos(infos)
        else:
            self.infos, self.metadata = sorted(infos, key=lambda e: e["timestamp"]), {}
        if not self.infos:
            raise InputError("infos", "at least one info record", "none")
        self.config = config
        self.train = bool(train)
        self.seed = int(seed)
        self.scene_start = scene_starts([i["scene_token"] for i in self.infos],
                                        [len(i.get("sweeps", [None])) for i in self.infos])
        self.scene_id = scene_ids(self.scene_start)
        self.groups = sequence_groups(self.scene_id, config.sequences_split_num)
        self.group_start = np.concatenate([[True], self.groups[1:] != self.groups[:-1]])
        self._src_wh = tuple(config.src_wh) if config.src_wh else None

    def __len__(self) -> int:
        return len(self.infos)

    # -- samplers ----------------------------------------------------------------------------------------------

    def train_sampler(self, batch_size: int, rank: Optional[int] = None, world_size: Optional[int] = None,
                      seed: int = 0, shuffle: bool = True) -> SequenceStreamSampler:
        """The sequence-streaming batch sampler over this dataset's sequences."""
        return SequenceStreamSampler(self.groups, batch_size, rank, world_size, seed, shuffle)

    def test_sampler(self, rank: Optional[int] = None, world_size: Optional[int] = None) -> SceneSampler:
        """Whole scenes in time order, sharded by rank."""
        return SceneSampler(self.scene_id, rank, world_size)

    # -- paths and cameras -------------------------------------------------------------------------------------

    def resolve(self, path: str) -> str:
        """A stored data path, remapped under ``config.data_root`` (from its ``samples/`` / ``sweeps/`` part on)."""
        root = self.config.data_root
        if root is None:
            return path
        parts = Path(path).parts
        for anchor in ("samples", "sweeps"):
            if anchor in parts:
                return os.path.join(root, *parts[len(parts) - 1 - parts[::-1].index(anchor):])
        return path if os.path.isabs(path) else os.path.join(root, path)

    @property
    def src_wh(self) -> Tuple[int, int]:
        """Camera image size (W, H): the config's, or the first image's header."""
        if self._src_wh is None:
            cam = next(iter(self._cams(self.infos[0]).values()))
            with Image.open(self.resolve(cam["data_path"])) as im:
                self._src_wh = tuple(im.size)
        return self._src_wh

    def _cams(self, info: Mapping[str, Any]) -> Mapping[str, Mapping[str, Any]]:
        cams = info.get("cams")
        if not isinstance(cams, Mapping) or len(cams) == 0:
            raise InputError(f"info {info.get('token', '?')} field 'cams'", "a dict of camera entries",
                             repr(type(cams)), T._fix())
        return cams

    def camera_matrices(self, info: Mapping[str, Any]) -> Tuple[np.ndarray, np.ndarray, List[str]]:
        """lidar2img float64 (C, 4, 4) of the source images, intrinsics float64 (C, 3, 3), image paths."""
        cams = self._cams(info)
        l2i = np.stack([lidar_to_image(c) for c in cams.values()])
        k = np.stack([np.asarray(c["cam_intrinsic"], dtype=np.float64).reshape(3, 3) for c in cams.values()])
        return l2i, k, [self.resolve(c["data_path"]) for c in cams.values()]

    # -- augmentation ------------------------------------------------------------------------------------------

    def draw_aug(self, index: int, aug_seed: int) -> ImageAug:
        """The geometric augmentation of sample ``index`` (test: deterministic; train: from the seed)."""
        ranges = self.config.aug_ranges(self.src_wh)
        if not self.train:
            return ranges.test_aug()
        key = (aug_seed,) if self.config.keep_consistent_seq_aug else (aug_seed, index)
        return ranges.sample(_rng(*key))

    def _key(self, key: Union[int, SampleKey, Mapping[str, Any]]) -> SampleKey:
        if isinstance(key, SampleKey):
            return key
        if isinstance(key, Mapping):
            index = int(key.get("index", key.get("idx")))
            return SampleKey(index, int(key.get("aug_seed", 0)), bool(key.get("new_sequence", False)),
                             int(key.get("step", 0)))
        index = int(key)
        if index < 0:
            index += len(self)
        group_seed = int(_rng(self.seed, int(self.groups[index])).integers(1 << 62))
        new = bool(self.scene_start[index] if not self.train else self.group_start[index])
        return SampleKey(index, group_seed, new)

    # -- the item ----------------------------------------------------------------------------------------------

    def __getitem__(self, key: Union[int, SampleKey, Mapping[str, Any]]) -> Dict[str, Any]:
        """One item. ``key``: an index; a :class:`SampleKey` (from the training sampler); or a dict with
        ``index`` and optionally ``aug_seed``, ``new_sequence``, ``step`` and ``aug`` (an :class:`ImageAug` or its
        dict, used as given instead of drawing one)."""
        k = self._key(key)
        forced = key.get("aug") if isinstance(key, Mapping) else None
        if not 0 <= k.index < len(self):
            raise IndexError(f"index {k.index} out of range for {len(self)} samples")
        info = self.infos[k.index]
        cfg = self.config
        l2g = T.lidar2global(info)
        out: Dict[str, Any] = {
            "index": k.index, "token": info["token"], "scene_token": info["scene_token"],
            "timestamp": float(info["timestamp"]) / 1e6, "new_sequence": bool(k.new_sequence),
            "sampler_step": int(k.step),
        }
        if forced is not None:
            aug = forced if isinstance(forced, ImageAug) else ImageAug.from_dict(forced)
        else:
            aug = self.draw_aug(k.index, k.aug_seed) if cfg.with_images else None
        rot3d = rotation_3d(aug.rotate_3d) if aug is not None and aug.rotate_3d else np.eye(4)
        inv_rot3d = rot3d.T
        if cfg.with_images:
            out.update(self._images(info, k, aug, inv_rot3d))
        l2g = l2g @ inv_rot3d
        out["T_global"] = torch.from_numpy(l2g)
        out["T_global_inv"] = torch.from_numpy(np.linalg.inv(l2g))
        out["ego_status"] = torch.from_numpy(np.asarray(info.get("ego_status", np.zeros(10)),
                                                        dtype=np.float32).reshape(10))
        if "gt_boxes" in info:
            out.update(self._targets(info, k.index, aug))
        return out

    def _images(self, info: Mapping[str, Any], k: SampleKey, aug: ImageAug, inv_rot3d: np.ndarray) -> Dict[str, Any]:
        cfg = self.config
        l2i, intr, paths = self.camera_matrices(info)
        a = aug.matrix()
        imgs, proj = [], []
        for c, path in enumerate(paths):
            raw = load_image_bgr(path)
            if (raw.shape[1], raw.shape[0]) != tuple(self.src_wh):
                raise InputError(f"camera image {path}", f"size {self.src_wh} (W, H) like the first image",
                                 f"{(raw.shape[1], raw.shape[0])}", "set DatasetConfig.src_wh or resize the images")
            img = resize_crop_flip_rotate(raw, aug)
            imgs.append(img)
            proj.append(a @ l2i[c])
        proj = np.stack(proj)
        out: Dict[str, Any] = {}
        if self.train and cfg.with_depth:
            pts = T.load_points(self.resolve(info["lidar_path"]), cfg.load_dim)
            depth = T.depth_maps(pts, proj, (aug.out_wh[1], aug.out_wh[0]), cfg.depth_downsample,
                                 cfg.min_depth, cfg.max_depth)
            out["gt_depth"] = [torch.from_numpy(d) for d in depth]
        if self.train and cfg.photometric:
            imgs = [photometric_distortion(img, _rng(k.aug_seed, k.index, c), cfg.photometric_cfg)
                    for c, img in enumerate(imgs)]
        imgs = [hwc_to_chw(normalize_image(img, cfg.mean, cfg.std)) for img in imgs]
        intr = intr * aug.resize
        out.update({
            "img": torch.from_numpy(np.stack(imgs)),
            "projection_mat": torch.from_numpy((proj @ inv_rot3d).astype(np.float32)),
            "image_wh": torch.tensor([aug.out_wh] * len(paths), dtype=torch.float32),
            "cam_intrinsic": torch.from_numpy(intr.astype(np.float32)),
            "focal": torch.from_numpy(intr[:, 0, 0].astype(np.float32)),
            "aug": aug.to_dict(),
        })
        return out

    def _targets(self, info: Mapping[str, Any], index: int, aug: Optional[ImageAug]) -> Dict[str, Any]:
        cfg = self.config
        det = T.detection_targets(info, cfg.classes, cfg.range_m, cfg.with_velocity)
        labels, pts = T.map_targets(info.get("map_annos", {}), cfg.map_sample_num, cfg.map_permute)
        out: Dict[str, Any] = {}
        boxes, agent_abs, agent_off = det["boxes"], det["agent_fut_trajs"], det["agent_fut_offsets"]
        ego = T.ego_targets(info) if "gt_ego_fut_trajs" in info else None
        ego_traj = ego["fut_trajs"] if ego else np.zeros((T.EGO_STEPS, 2), np.float32)
        if aug is not None and aug.rotate_3d:
            boxes, agent_abs, agent_off, ego_traj, pts = T.rotate_targets_z(
                aug.rotate_3d, boxes, agent_abs, agent_off, ego_traj, pts)
        out.update({
            "gt_bboxes_3d": torch.from_numpy(boxes.astype(np.float32)),
            "gt_labels_3d": torch.from_numpy(det["labels"]),
            "instance_ids": torch.from_numpy(det["instance_ids"]),
            "agent_fut_trajs": torch.from_numpy(agent_abs),
            "agent_fut_offsets": torch.from_numpy(agent_off),
            "agent_fut_masks": torch.from_numpy(det["agent_fut_masks"]),
            "gt_map_labels": torch.from_numpy(labels),
            "gt_map_pts": torch.from_numpy(pts),
        })
        if ego:
            out.update({
                "ego_fut_trajs": torch.from_numpy(ego_traj),
                "ego_fut_masks": torch.from_numpy(ego["fut_masks"]),
                "ego_fut_cmd": torch.from_numpy(ego["fut_cmd"]),
                "command": torch.tensor(ego["command"], dtype=torch.int64),
            })
            if not self.train and cfg.with_fut_boxes:
                out["fut_boxes"] = [torch.from_numpy(b) for b in T.future_boxes(self.infos, index)]
        return out

    def with_config(self, **changes: Any) -> "NuScenesE2EDataset":
        """A dataset over the same infos with some config fields changed."""
        other = object.__new__(type(self))
        other.__dict__.update(self.__dict__)
        other.config = replace(self.config, **changes)
        other._src_wh = tuple(other.config.src_wh) if other.config.src_wh else self._src_wh
        return other
