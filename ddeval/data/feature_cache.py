"""The feature cache: a stage-2 model's ``planner_inputs`` (stage 1's outputs) per sample in scene order, npz + JSON.

Layout (written by ``ddeval cache-features``, :mod:`ddeval.engine.cache_features`)::

    DIR/<split>/manifest.json        {"format": "ddeval-feature-cache", "format_version": 2, "split", "key",
                                      "checkpoint": {"path", "sha256", "iteration"}, "perception_sha256",
                                      "fields": {name: {"dtype", "batched"}}, "num_samples", "bytes",
                                      "bytes_per_sample", "samples": [{"file", "sha256", "bytes", "scene_id",
                                      "token", "scene_token", "timestamp", poses}, ...]}
    DIR/<split>/samples/000000.npz   one sample (dataset index order = time order, scenes contiguous); loads with
                                     ``np.load(allow_pickle=False)``

A sample file holds one array per field of the model's ``planner_inputs(batch)`` for that sample (the batch
dimension dropped): FPN maps (fields named ``feature_map*``) in float16, everything else in the dtype the model gave
(float32 features / logits / boxes, int64 ids and indices, float64 poses and timestamps), so the cached planner
inputs equal the live ones exactly but for the maps' float16 rounding. ``fields[name]["batched"]`` says whether the
field was a (B, ...) tensor (stacked again by :meth:`FeatureDataset.collate`) or a list of B variable-size tensors
(kept a list). ``key`` is the config that decides those values (the model config's ``feature_cache_key()``, the
input size and the dataset settings) and ``perception_sha256`` the digest of the weights that made them
(:func:`weights_digest`): a run whose config or weights differ is refused (:func:`check_compatible`). Each file's
SHA-256 is checked when it is read, its size when the cache is opened.
"""
from __future__ import annotations

import hashlib
import io
import json
import os
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from ddeval.config import config_to_dict
from ddeval.data.sampler import key_index, sequence_groups
from ddeval.errors import InputError
from ddeval.fileio import atomic_write, atomic_write_json, read_json
from ddeval.interfaces import CACHED_FEATURES

FORMAT = "ddeval-feature-cache"
#: Bump when the files or their meaning change; readers refuse other versions (and say why, `VERSION_CHANGES`).
FORMAT_VERSION = 2
#: Why a cache of an older version is refused: what changed in the next version.
VERSION_CHANGES = {
    1: "version 1, before issue 18, stored the det / map anchor embeds of the last decoder layer's input anchors; "
       "version 2 stores those of the final (refined) anchors, which stage 2 reads",
}
MANIFEST = "manifest.json"
SAMPLES = "samples"
#: Fields whose name starts with this are stored in float16 (the FPN maps); the rest keep their dtype.
HALF_PREFIX = "feature_map"
#: Info fields kept per sample in the manifest (``ddeval test`` reads the poses; the scenes order the batches).
INFO_KEYS = ("token", "scene_token", "timestamp", "lidar2ego_translation", "lidar2ego_rotation",
             "ego2global_translation", "ego2global_rotation")
#: Dataset settings that do not change the cached values (where the images are, how training cuts scenes).
DATASET_IGNORED = ("data_root", "sequences_split_num")
FIX = ("re-create it with `ddeval cache-features CONFIG --checkpoint STAGE1 --data INFOS_DIR --split SPLIT --out DIR "
       "--overwrite`")


def split_dir(features_dir: str, split: str) -> str:
    """``DIR/<split>``: where the cache of one split lives."""
    return os.path.join(features_dir, split)


# ------------------------------------------------------------------------------------------------ identity
def cache_key(experiment: Any) -> Dict[str, Any]:
    """What decides the cached values: the model config's ``feature_cache_key()``, ``data.input_size`` and the
    dataset settings (JSON-normalised)."""
    model_cfg = experiment.model
    if not callable(getattr(model_cfg, "feature_cache_key", None)):
        raise InputError(f"model config {type(model_cfg).__name__}", "a config with feature_cache_key() (a model "
                         "with planner_inputs, e.g. SparseDriveConfig)", "none",
                         "cache features of a stage-2 planner config (configs/tiny_stage2.py, sparsedrive_*_stage2.py)")
    dataset = experiment.data.dataset
    ds = {k: v for k, v in config_to_dict(dataset).items() if k not in DATASET_IGNORED} if dataset else None
    key = {"model": config_to_dict(model_cfg.feature_cache_key()), "input_size": list(experiment.data.input_size),
           "dataset": ds}
    return json.loads(json.dumps(key, sort_keys=True))


def key_sha256(key: Mapping[str, Any]) -> str:
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()


def weights_digest(model: torch.nn.Module) -> str:
    """SHA-256 over the model's perception weights: every state-dict tensor outside ``model.init_new_prefixes``
    (the planner's own parameters) and the temporal caches (``*._extra_state``), by name, dtype, shape and bytes."""
    prefixes = tuple(getattr(model, "init_new_prefixes", ()))
    h = hashlib.sha256()
    for name, value in sorted(model.state_dict().items()):
        if name.endswith("_extra_state") or name.startswith(prefixes) or not isinstance(value, torch.Tensor):
            continue
        t = value.detach().cpu().contiguous().reshape(-1)
        h.update(f"{name}:{t.dtype}:{tuple(value.shape)};".encode())
        h.update(t.view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


# ------------------------------------------------------------------------------------------------ writing
def sample_arrays(inputs: Mapping[str, Any], i: int) -> Dict[str, np.ndarray]:
    """Sample ``i`` of a ``planner_inputs`` dict: (B, ...) tensors indexed, lists of B tensors picked; FPN maps
    (``feature_map*``) as float16."""
    out: Dict[str, np.ndarray] = {}
    for name, value in inputs.items():
        t = torch.as_tensor(value[i]).detach().cpu()
        if name.startswith(HALF_PREFIX):
            t = t.to(torch.float16)
        out[name] = t.numpy()
    return out


def field_spec(inputs: Mapping[str, Any]) -> Dict[str, Dict[str, Any]]:
    """{name: {"dtype", "batched"}} of a ``planner_inputs`` dict (batched = a (B, ...) tensor, else a list)."""
    spec = {}
    for name, value in inputs.items():
        first = value[0] if isinstance(value, (list, tuple)) else value
        dtype = torch.float16 if name.startswith(HALF_PREFIX) else torch.as_tensor(first).dtype
        spec[name] = {"dtype": str(dtype).replace("torch.", ""), "batched": isinstance(value, torch.Tensor)}
    return spec


class CacheWriter:
    """Writes sample files into a (staged) split folder and collects the manifest entries; nothing else is kept in
    memory, so memory does not grow with the split."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        (self.folder / SAMPLES).mkdir(parents=True, exist_ok=True)
        self.entries: List[Dict[str, Any]] = []
        self.fields: Optional[Dict[str, Dict[str, Any]]] = None

    def add(self, inputs: Mapping[str, Any], infos: Sequence[Mapping[str, Any]], scene_ids: Sequence[int]) -> None:
        """Write every sample of one ``planner_inputs`` batch (``infos`` / ``scene_ids``: one per sample)."""
        spec = field_spec(inputs)
        if self.fields is None:
            self.fields = spec
        elif spec != self.fields:
            raise InputError("planner_inputs", f"the same fields for every batch {self.fields}", str(spec))
        for i, (info, scene) in enumerate(zip(infos, scene_ids)):
            buf = io.BytesIO()
            np.savez(buf, **sample_arrays(inputs, i))
            data = buf.getvalue()
            rel = f"{SAMPLES}/{len(self.entries):06d}.npz"
            atomic_write(self.folder / rel, lambda f: f.write(data))
            entry = {"file": rel, "sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data),
                     "scene_id": int(scene)}
            entry.update({k: _jsonable(info[k]) for k in INFO_KEYS})
            self.entries.append(entry)

    def finish(self, header: Mapping[str, Any]) -> Dict[str, Any]:
        """Write ``manifest.json`` (the completion marker, last) and return it."""
        total = sum(e["bytes"] for e in self.entries)
        manifest = {"format": FORMAT, "format_version": FORMAT_VERSION, **header, "fields": self.fields or {},
                    "num_samples": len(self.entries), "bytes": total,
                    "bytes_per_sample": round(total / max(len(self.entries), 1), 1), "samples": self.entries}
        atomic_write_json(self.folder / MANIFEST, manifest, indent=1)
        return manifest


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.integer, np.floating)):
        return value.item()
    return list(value) if isinstance(value, tuple) else value


# ------------------------------------------------------------------------------------------------ reading
class FeatureCache:
    """One split of a feature cache, opened and checked (format, version, split, every file's size)."""

    def __init__(self, folder: str, split: str):
        self.folder = Path(folder)
        where = f"feature cache {self.folder}"
        m = read_json(self.folder / MANIFEST, f"{where} manifest", FIX, dict)
        found = (m.get("format"), m.get("format_version"))
        if found != (FORMAT, FORMAT_VERSION):
            reason = VERSION_CHANGES.get(found[1]) if found[0] == FORMAT else None
            raise InputError(where, f"format {FORMAT!r} version {FORMAT_VERSION}",
                             f"{found[0]!r} version {found[1]}" + (f" ({reason})" if reason else ""), FIX)
        if m.get("split") != split:
            raise InputError(where, f"the cache of split {split!r}", f"split {m.get('split')!r}",
                             f"pass the split it holds, or {FIX}")
        self.manifest, self.samples, self.fields = m, list(m["samples"]), dict(m["fields"])
        if not self.samples:
            raise InputError(where, "at least one sample", "none", FIX)
        for e in self.samples:
            size = os.path.getsize(self.folder / e["file"]) if (self.folder / e["file"]).is_file() else None
            if size != e["bytes"]:
                raise InputError(f"{where} file {e['file']}", f"{e['bytes']} bytes (from the manifest)",
                                 "no file" if size is None else f"{size} bytes (truncated or replaced)", FIX)
        self.infos: List[Dict[str, Any]] = [{k: e[k] for k in INFO_KEYS} for e in self.samples]
        self.scene_id = np.asarray([e["scene_id"] for e in self.samples], dtype=np.int64)

    def __len__(self) -> int:
        return len(self.samples)

    def load(self, index: int) -> Dict[str, torch.Tensor]:
        """Sample ``index``'s fields as tensors (float16 maps stay float16), after checking its SHA-256."""
        e = self.samples[index]
        path = self.folder / e["file"]
        data = path.read_bytes()
        digest = hashlib.sha256(data).hexdigest()
        if digest != e["sha256"]:
            raise InputError(f"feature cache file {path}", f"SHA-256 {e['sha256'][:12]}… (from the manifest)",
                             f"{digest[:12]}… (the file changed or is damaged)", FIX)
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            return {k: torch.from_numpy(z[k].copy()) for k in self.fields}


def open_feature_cache(features_dir: Optional[str], split: str) -> FeatureCache:
    """The checked cache of ``split`` under ``features_dir`` (``data.features_dir``)."""
    if not features_dir:
        raise InputError("data.features_dir", "the `ddeval cache-features --out` folder", "none set",
                         "--set data.features_dir=DIR")
    folder = split_dir(features_dir, split)
    if not os.path.isfile(os.path.join(folder, MANIFEST)):
        names = os.listdir(features_dir) if os.path.isdir(features_dir) else []
        found = sorted(d for d in names if os.path.isfile(os.path.join(features_dir, d, MANIFEST)))
        raise InputError(f"split {split!r}", f"a feature cache {folder}/{MANIFEST}",
                         f"caches of splits {found}" if found else f"no feature cache under {features_dir}",
                         f"run `ddeval cache-features CONFIG --checkpoint STAGE1 --split {split} --out {features_dir}`")
    return FeatureCache(folder, split)


def check_compatible(cache: FeatureCache, experiment: Any, model: torch.nn.Module) -> None:
    """Refuse a cache made with another perception config or other perception weights than ``model``'s."""
    where = f"feature cache {cache.folder}"
    want, have = cache_key(experiment), cache.manifest.get("key")
    if want != have:
        diffs = _diff(have or {}, want)
        raise InputError(where, "one made with this config's perception settings", f"differences (cache -> config) "
                         f"{diffs}", f"use the config it was made with, or {FIX}")
    digest = weights_digest(model)
    if digest != cache.manifest.get("perception_sha256"):
        ck = cache.manifest.get("checkpoint", {})
        raise InputError(where, f"perception weights with digest {str(cache.manifest.get('perception_sha256'))[:12]}… "
                         f"(of {ck.get('path')}, sha256 {str(ck.get('sha256'))[:12]}…)",
                         f"a model whose perception weights digest to {digest[:12]}…",
                         "train from the cache's stage-1 checkpoint (model.init_from) and test the checkpoints of "
                         f"that run, or {FIX}")


def feature_record(cache: FeatureCache) -> Dict[str, Any]:
    """What a predictions file / training log records of the cache it ran on."""
    m = cache.manifest
    return {"path": str(cache.folder.resolve()), "split": m.get("split"), "num_samples": m.get("num_samples"),
            "checkpoint": m.get("checkpoint"), "perception_sha256": m.get("perception_sha256")}


def _diff(a: Mapping[str, Any], b: Mapping[str, Any], prefix: str = "") -> str:
    keys = sorted(set(a) | set(b))
    parts = []
    for k in keys:
        x, y = a.get(k), b.get(k)
        if isinstance(x, dict) and isinstance(y, dict):
            inner = _diff(x, y, f"{prefix}{k}.")
            parts += [inner] if inner else []
        elif x != y:
            parts.append(f"{prefix}{k}: {x!r} -> {y!r}")
    return "; ".join(p for p in parts[:6] if p)


# ------------------------------------------------------------------------------------------------ the dataset
class FeatureDataset(Dataset):
    """The cache as a dataset: item = one sample's planner inputs plus ``token``, ``index``, ``new_sequence`` and
    ``cached_features=True``; keys are ints (test) or :class:`SampleKey` (the training sampler)."""

    def __init__(self, cache: FeatureCache, sequences_split_num: int = 2):
        self.cache = cache
        self.scene_id = cache.scene_id
        self.scene_start = np.concatenate([[True], self.scene_id[1:] != self.scene_id[:-1]])
        self.groups = sequence_groups(self.scene_id, sequences_split_num)

    def __len__(self) -> int:
        return len(self.cache)

    def __getitem__(self, key: Any) -> Dict[str, Any]:
        index, new = key_index(key, self.scene_start)
        item: Dict[str, Any] = self.cache.load(index)
        item.update(token=self.cache.samples[index]["token"], index=index, new_sequence=bool(new))
        return item

    def collate(self, items: List[Dict[str, Any]]) -> Dict[str, Any]:
        """Stack the batched fields, keep the variable-size ones as lists of B tensors."""
        out: Dict[str, Any] = {CACHED_FEATURES: True, "token": [it["token"] for it in items],
                               "index": torch.tensor([it["index"] for it in items], dtype=torch.int64),
                               "new_sequence": torch.tensor([it["new_sequence"] for it in items], dtype=torch.bool)}
        for name, spec in self.cache.fields.items():
            values = [it[name] for it in items]
            out[name] = torch.stack(values) if spec["batched"] else values
        return out
