"""Batches for the engine: the training stream (sequence sampler, resumable by step) and the test order (whole
scenes per rank), for both loaders of ``DataConfig.loader``.

* ``"infos"``: image-free batches from the info records (:class:`ddeval.data.info_batches.InfoBatches`), plus
  ``index`` (B,) int64 and ``new_sequence`` (B,) bool;
* ``"images"``: the camera dataset (:class:`ddeval.data.dataset.NuScenesE2EDataset`) and its collate;
* ``"features"``: a stage-2 model's cached planner inputs (:class:`ddeval.data.feature_cache.FeatureDataset`, from
  ``data.features_dir``), in the images dataset's sample order, so the sequences and scenes are the same;
* ``"gt_perception"``: the ground-truth-perception items (:class:`ddeval.data.gt_perception.GTPerceptionDataset`:
  the images dataset's targets without images, plus the GT boxes / ids / polylines as the planner's perception,
  perturbed by ``data.perception_noise``), in the same order.

Training: ``SequenceStreamSampler`` over the sequences of the split (scenes cut in ``sequences_split_num``
chunks), with ``batch_size / world_size`` slots per rank; the batch of iteration ``it`` is a pure function of
``(seed, it)``, which is what makes resuming exact. Testing: each rank takes a contiguous block of whole scenes
(``shard_scenes``); "infos" batches never cross a scene boundary (so a sample's batch, hence its prediction, does
not depend on the number of processes), "images" and "features" batches hold one frame (temporal models).
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Callable, Dict, List, Mapping, Optional, Sequence

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from ddeval.data.info_file import load_infos
from ddeval.data.info_batches import InfoBatches
from ddeval.data.sampler import (SequenceStreamSampler, key_index, scene_ids, scene_starts, sequence_groups,
                                 shard_scenes)
from ddeval.errors import InputError


def infos_path(infos_dir: str, split: str) -> str:
    """``INFOS_DIR/<split>.pkl`` (as ``ddeval create-data`` writes them), or ``split`` itself if it is a file."""
    if split.endswith(".pkl") and os.path.isfile(split):
        return split
    path = os.path.join(infos_dir, f"{split}.pkl")
    if not os.path.isfile(path):
        found = sorted(f for f in os.listdir(infos_dir) if f.endswith(".pkl")) if os.path.isdir(infos_dir) else []
        raise InputError(f"split {split!r}", f"an info file {path}",
                         f"info files {found}" if found else f"no folder or no .pkl files at {infos_dir}",
                         "run `ddeval create-data --out INFOS_DIR` and pass --data INFOS_DIR (or set data.infos_dir)")
    return path


class KeyedInfoBatches(Dataset):
    """:class:`InfoBatches` indexed by a :class:`SampleKey` or an int; adds ``index`` and ``new_sequence``."""

    def __init__(self, infos: Sequence[Mapping[str, Any]], sequences_split_num: int = 2):
        self.base = InfoBatches(infos)
        infos = self.base.infos
        starts = scene_starts([i["scene_token"] for i in infos], [len(i.get("sweeps", [None])) for i in infos])
        self.scene_id = scene_ids(starts)
        self.groups = sequence_groups(self.scene_id, sequences_split_num)
        self.scene_start = starts

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, key: Any) -> Dict[str, object]:
        index, new = key_index(key, self.scene_start)
        item = self.base[index]
        item["index"] = torch.tensor(index, dtype=torch.int64)
        item["new_sequence"] = torch.tensor(bool(new))
        return item

    @staticmethod
    def collate(items: List[Dict[str, object]]) -> Dict[str, object]:
        return InfoBatches.collate(items)


@dataclass
class Source:
    """A dataset, its collate function, scene ids and sequence groups (per dataset index, time order), its sample
    tokens and info records (same order; ``ddeval test`` reads the poses there)."""

    dataset: Dataset
    collate: Callable[[List[Any]], Dict[str, Any]]
    scene_id: np.ndarray
    groups: np.ndarray
    tokens: List[str]
    infos: Sequence[Mapping[str, Any]] = ()


def build_source(data_cfg: Any, split: str, train: bool, seed: int = 0) -> Source:
    """The dataset of ``split`` for ``data_cfg.loader`` ("infos", "images" or "features")."""
    split_num = int(getattr(data_cfg, "sequences_split_num", 2))
    if data_cfg.loader == "features":
        from ddeval.data.feature_cache import FeatureDataset, open_feature_cache

        fds = FeatureDataset(open_feature_cache(data_cfg.features_dir, split), split_num)
        return Source(fds, fds.collate, fds.scene_id, fds.groups, [i["token"] for i in fds.cache.infos],
                      fds.cache.infos)
    path = infos_path(data_cfg.infos_dir, split)
    if data_cfg.loader == "infos":
        infos, _ = load_infos(path)
        if not infos:
            raise InputError(f"info file {path}", "at least one info record", "none")
        ds = KeyedInfoBatches(infos, split_num)
        return Source(ds, ds.collate, ds.scene_id, ds.groups, [i["token"] for i in ds.base.infos],
                      ds.base.infos)
    if data_cfg.loader == "images":
        return _image_source(data_cfg, path, train, seed, split_num)
    if data_cfg.loader == "gt_perception":
        return _gt_perception_source(data_cfg, path, train, seed, split_num)
    raise InputError("data.loader", "'infos', 'images', 'features' or 'gt_perception'", repr(data_cfg.loader))


def check_split(data_cfg: Any, split: str, infos_dir: Optional[str] = None) -> None:
    """Refuse a missing split before any work: its info file, or its feature cache for loader 'features'."""
    if data_cfg.loader == "features":
        from ddeval.data.feature_cache import open_feature_cache

        open_feature_cache(data_cfg.features_dir, split)
    else:
        infos_path(infos_dir or data_cfg.infos_dir, split)


def _image_source(data_cfg: Any, path: str, train: bool, seed: int, split_num: int) -> Source:
    from dataclasses import replace

    from ddeval.data.collate import collate
    from ddeval.data.dataset import DatasetConfig, NuScenesE2EDataset

    cfg = getattr(data_cfg, "dataset", None) or DatasetConfig(input_wh=tuple(data_cfg.input_size))
    cfg = replace(cfg, sequences_split_num=split_num)
    ds = NuScenesE2EDataset(path, cfg, train=train, seed=seed)
    return Source(ds, collate, ds.scene_id, ds.groups, [i["token"] for i in ds.infos], ds.infos)


def _gt_perception_source(data_cfg: Any, path: str, train: bool, seed: int, split_num: int) -> Source:
    from dataclasses import replace

    from ddeval.data.dataset import DatasetConfig
    from ddeval.data.gt_perception import GTPerceptionDataset

    cfg = getattr(data_cfg, "dataset", None) or DatasetConfig(input_wh=tuple(data_cfg.input_size))
    ds = GTPerceptionDataset(path, replace(cfg, sequences_split_num=split_num), data_cfg.perception_noise, train,
                             seed)
    return Source(ds, ds.collate, ds.scene_id, ds.groups, [i["token"] for i in ds.infos], ds.infos)


def make_train_sampler(source: Source, local_batch: int, rank: int, world_size: int,
                       seed: int) -> SequenceStreamSampler:
    """The sequence-streaming batch sampler of the run (the same global slots on every rank)."""
    return SequenceStreamSampler(source.groups, local_batch, rank, world_size, seed=seed, shuffle=True)


def scene_batches(source: Source, batch_size: int, rank: int, world_size: int) -> List[List[int]]:
    """This rank's test batches: dataset indices of its whole scenes, in time order, chunked per scene."""
    mine = shard_scenes(source.scene_id, world_size)[rank]
    size = batch_size if isinstance(source.dataset, KeyedInfoBatches) else 1
    batches: List[List[int]] = []
    for scene in np.unique(source.scene_id[mine]) if len(mine) else []:
        idx = mine[source.scene_id[mine] == scene]
        batches += [idx[i:i + size].tolist() for i in range(0, len(idx), size)]
    return batches


def to_device(batch: Any, device: torch.device) -> Any:
    """Move every tensor of a (nested) batch to ``device``; other values unchanged."""
    if isinstance(batch, torch.Tensor):
        return batch.to(device, non_blocking=True)
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, list):
        return [to_device(v, device) for v in batch]
    if isinstance(batch, tuple):
        return tuple(to_device(v, device) for v in batch)
    return batch


def infer_loader(source: Source, batches: List[List[int]], num_workers: int = 0) -> Optional[DataLoader]:
    """A DataLoader over precomputed index batches (None when this rank has none)."""
    if not batches:
        return None
    return DataLoader(source.dataset, batch_sampler=batches, collate_fn=source.collate, num_workers=num_workers)
