"""Checkpoints: atomic writing, safe loading (``weights_only=True``), strict model loading, RNG state capture.

A ddeval training checkpoint is a dict of tensors and plain Python values only (so ``torch.load(weights_only=True)``
reads it)::

    format, format_version   "ddeval.checkpoint", 1
    iteration                iterations completed (the next one to run)
    model                    the model's state_dict
    optimizer, scheduler     AdamW state_dict; WarmupCosineLR state (base lr, last iteration, schedule)
    scaler                   torch.amp.GradScaler state_dict ({} when AMP fp16 is off)
    rng                      per rank: {"python", "numpy", "torch", "cuda"} generator states
    sampler                  SequenceStreamSampler.state_at(iteration) (the next step and its settings)
    nonfinite_streak         skipped (nan / inf) steps in a row at save time
    world_size, global_batch processes and samples per step of the run that wrote it
    config                   the resolved config, JSON text of ddeval.config.config_to_dict
    anchors                  JSON text of the model's ``anchor_metadata`` (or null)
    init_from                {"path", "sha256", "iteration", "loaded", "new_keys"} of the checkpoint that
                             ``model.init_from`` loaded at iteration 0 (kept through resumes), or null
    torch_version, ddeval_version, created (unix seconds)

Files are written to a temporary name in the destination folder, flushed, fsync'ed and renamed (``os.replace``):
a run killed at any moment leaves either the previous file or the new one, never half a file.
"""
from __future__ import annotations

import json
import os
import random
from typing import Any, Dict, List, Mapping, Optional, Tuple

import numpy as np
import torch

from ddeval.fileio import atomic_write, atomic_write_text, sha256_file
from torch import nn

from ddeval.errors import DdevalError, InputError

FORMAT = "ddeval.checkpoint"
FORMAT_VERSION = 1
LIST_LIMIT = 12  # keys shown per category in a mismatch message


class CheckpointMismatchError(DdevalError):
    """A state dict does not fit the model: lists the missing, unexpected and mis-shaped keys."""

    def __init__(self, where: str, missing: List[str], unexpected: List[str],
                 mis_shaped: List[Tuple[str, Tuple[int, ...], Tuple[int, ...]]]):
        parts = [f"{where}: the checkpoint does not match the model"]
        parts.append(f"missing in checkpoint ({len(missing)}): {_clip(missing)}")
        parts.append(f"unexpected in checkpoint ({len(unexpected)}): {_clip(unexpected)}")
        shapes = [f"{k} checkpoint {list(c)} vs model {list(m)}" for k, c, m in mis_shaped]
        parts.append(f"mis-shaped ({len(mis_shaped)}): {_clip(shapes)}")
        parts.append("build the model with the config the checkpoint was trained with (its config is stored in "
                     "the checkpoint under 'config'), or convert the weights explicitly")
        super().__init__("; ".join(parts))
        self.missing, self.unexpected, self.mis_shaped = missing, unexpected, mis_shaped


def _clip(items: List[str]) -> str:
    if not items:
        return "none"
    shown = ", ".join(items[:LIST_LIMIT])
    return shown + (f", ... (+{len(items) - LIST_LIMIT} more)" if len(items) > LIST_LIMIT else "")


# ------------------------------------------------------------------------------------------------ writing / reading
def atomic_torch_save(obj: Any, path: str) -> None:
    """``torch.save`` to ``path`` atomically (temporary file + fsync + ``os.replace``)."""
    atomic_write(path, lambda f: torch.save(obj, f))


def load_checkpoint(path: str, map_location: str | torch.device = "cpu") -> Dict[str, Any]:
    """Read a checkpoint with ``torch.load(weights_only=True)`` (never runs pickled code).

    Returns the dict as stored. A file that is not a torch checkpoint, or that needs arbitrary unpickling, raises
    :class:`InputError` naming the file.
    """
    if not os.path.isfile(path):
        found = "a directory without iter_*.pt files" if os.path.isdir(path) else f"no file at {path}"
        raise InputError("checkpoint", "an existing checkpoint file", found,
                         "pass a file written by `ddeval train` (WORK_DIR/iter_*.pt) or its work dir")
    try:
        obj = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # noqa: BLE001 -- any bytes: the unpickler raises KeyError, IndexError, struct.error ...
        raise InputError(f"checkpoint {path}", "a torch checkpoint of tensors and plain values "
                         "(loadable with weights_only=True)", _load_failure(exc),
                         "pass a checkpoint written by `ddeval train`, or re-save the weights as a plain "
                         "state_dict; ddeval never unpickles arbitrary objects") from None
    if not isinstance(obj, dict):
        raise InputError(f"checkpoint {path}", "a dict of tensors (a checkpoint or a state dict)",
                         type(obj).__name__, "pass a checkpoint written by `ddeval train`")
    return obj


def _load_failure(exc: BaseException) -> str:
    """What ``torch.load`` found, in one short phrase (its messages are paragraphs)."""
    text = " ".join(str(exc).split())
    if "WeightsUnpickler error:" in text:
        reason = text.split("WeightsUnpickler error:", 1)[1].split("Check the documentation", 1)[0].strip()
        return f"a file that is not a plain torch checkpoint ({reason})"
    if "zip archive" in text or isinstance(exc, EOFError):
        return f"a truncated or corrupted file ({text.split('. ', 1)[0] or type(exc).__name__})"
    return f"{type(exc).__name__}: {text[:160]}"


def model_state_from(obj: Mapping[str, Any], path: str) -> Dict[str, torch.Tensor]:
    """The model weights in a loaded checkpoint: ddeval's ``model``, mmcv's ``state_dict``, or a bare state dict."""
    if obj.get("format") == FORMAT:
        return dict(obj["model"])
    if isinstance(obj.get("state_dict"), Mapping):
        return dict(obj["state_dict"])
    if all(isinstance(v, torch.Tensor) or k.endswith("_extra_state") for k, v in obj.items()):
        return dict(obj)  # type: ignore[arg-type]
    raise InputError(f"checkpoint {path}", "a ddeval checkpoint, a {'state_dict': ...} dict or a bare state dict",
                     f"a dict with keys {sorted(obj)[:10]}")


def load_model_strict(model: nn.Module, state: Mapping[str, torch.Tensor], where: str = "checkpoint") -> None:
    """Load ``state`` into ``model`` only if keys and shapes match exactly; otherwise raise
    :class:`CheckpointMismatchError` listing every missing, unexpected and mis-shaped key at once."""
    own = model.state_dict()
    missing = sorted(k for k in own if k not in state)
    unexpected = sorted(k for k in state if k not in own)
    mis_shaped = sorted((k, tuple(state[k].shape), tuple(own[k].shape)) for k in own
                        if k in state and isinstance(own[k], torch.Tensor) and isinstance(state[k], torch.Tensor)
                        and tuple(state[k].shape) != tuple(own[k].shape))
    if missing or unexpected or mis_shaped:
        raise CheckpointMismatchError(where, missing, unexpected, mis_shaped)
    model.load_state_dict(state, strict=True)


# ------------------------------------------------------------------------------------------------ RNG state
def capture_rng_state() -> Dict[str, Any]:
    """Python, numpy, torch (CPU) and CUDA generator states, as weights_only-safe values (ints, tensors)."""
    version, internal, gauss = random.getstate()
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "python": [version, list(internal), gauss],
        "numpy": {"name": name, "keys": torch.from_numpy(np.asarray(keys, dtype=np.int64)), "pos": int(pos),
                  "has_gauss": int(has_gauss), "cached_gaussian": float(cached)},
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
    }


def restore_rng_state(state: Mapping[str, Any]) -> None:
    """Inverse of :func:`capture_rng_state` (CUDA states are restored when this process has CUDA)."""
    version, internal, gauss = state["python"]
    random.setstate((int(version), tuple(int(v) for v in internal), gauss))
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    torch.set_rng_state(state["torch"].cpu())
    if state.get("cuda") and torch.cuda.is_available():
        cuda = list(state["cuda"])
        if len(cuda) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all([c.cpu() for c in cuda])


# ------------------------------------------------------------------------------------------------ metadata
def anchor_metadata(model: nn.Module) -> Optional[str]:
    """JSON text of the model's ``anchor_metadata`` (attribute or method), or None when it has none."""
    meta = getattr(model, "anchor_metadata", None)
    if callable(meta):
        meta = meta()
    if meta is None:
        return None
    return json.dumps(meta, sort_keys=True, default=_json_default)


def _json_default(value: Any) -> Any:
    if isinstance(value, (np.ndarray, np.generic)):
        return value.tolist()
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().tolist()
    return str(value)


def check_format(obj: Mapping[str, Any], path: str) -> None:
    """Refuse a dict that is not a ddeval training checkpoint of this format version (resume needs one)."""
    if obj.get("format") != FORMAT:
        raise InputError(f"checkpoint {path}", f"format {FORMAT!r} (written by `ddeval train`)",
                         repr(obj.get("format")), "resume only from ddeval training checkpoints")
    if obj.get("format_version") != FORMAT_VERSION:
        raise InputError(f"checkpoint {path}", f"format_version {FORMAT_VERSION}", repr(obj.get("format_version")))


# ------------------------------------------------------------------------------------------------ work dir
class WorkDir:
    """The files of a training run: ``config.json``, ``log.jsonl``, ``iter_<N>.pt`` checkpoints, ``latest.json``."""

    PATTERN = "iter_{:07d}.pt"

    def __init__(self, root: str):
        self.root = os.path.abspath(root)
        self.config_json = os.path.join(self.root, "config.json")
        self.log = os.path.join(self.root, "log.jsonl")
        self.latest_json = os.path.join(self.root, "latest.json")

    def checkpoint(self, iteration: int) -> str:
        """Path of the checkpoint after ``iteration`` iterations."""
        return os.path.join(self.root, self.PATTERN.format(iteration))

    def checkpoints(self) -> List[Tuple[int, str]]:
        """(iteration, path) of the complete checkpoints here, by iteration."""
        if not os.path.isdir(self.root):
            return []
        out = []
        for name in os.listdir(self.root):
            if name.startswith("iter_") and name.endswith(".pt") and name[5:-3].isdigit():
                out.append((int(name[5:-3]), os.path.join(self.root, name)))
        return sorted(out)

    def latest(self) -> Optional[str]:
        """The checkpoint ``latest.json`` names (if it exists), else the highest ``iter_*.pt``, else None."""
        if os.path.isfile(self.latest_json):
            try:
                with open(self.latest_json, encoding="utf-8") as f:
                    path = os.path.join(self.root, json.load(f)["checkpoint"])
                if os.path.isfile(path):
                    return path
            except (ValueError, KeyError, TypeError):
                pass
        found = self.checkpoints()
        return found[-1][1] if found else None

    def mark_latest(self, path: str, iteration: int) -> None:
        """Point ``latest.json`` at ``path`` (atomically)."""
        atomic_write_text(self.latest_json,
                          json.dumps({"checkpoint": os.path.basename(path), "iteration": int(iteration)}) + "\n")

    def is_empty(self) -> bool:
        """True when the folder does not exist or holds nothing."""
        return not os.path.isdir(self.root) or not os.listdir(self.root)

    def clear(self) -> None:
        """Remove the files a run writes here (other files are left alone)."""
        for _, path in self.checkpoints():
            os.unlink(path)
        for path in (self.config_json, self.log, self.latest_json):
            if os.path.exists(path):
                os.unlink(path)
        for name in os.listdir(self.root) if os.path.isdir(self.root) else []:
            if name.startswith(".tmp_"):
                os.unlink(os.path.join(self.root, name))


def resolve_checkpoint(path: str) -> str:
    """A checkpoint file, or the latest checkpoint of a work dir."""
    if os.path.isdir(path):
        latest = WorkDir(path).latest()
        if latest is None:
            raise InputError("checkpoint", "a checkpoint file or a work dir with iter_*.pt files",
                             f"no checkpoint in {path}")
        return latest
    return path


# ------------------------------------------------------------------------------------------------ init_from
#: The value of ``model.init_from`` that starts a model with such a field from scratch on purpose.
INIT_NONE = "none"
INIT_KEY = "model.init_from"


def init_from_setting(model_cfg: Any) -> Optional[str]:
    """The checkpoint a model config starts from: ``model.init_from`` (a file or a work dir), or None when the
    config has no such field or sets it to ``"none"``.

    A model config with an ``init_from`` field (a stage-2 model, whose perception comes from a stage-1 run) must
    name it: an unset (None) or empty value raises :class:`InputError` naming the key, before anything is written.
    """
    if not hasattr(model_cfg, "init_from"):
        return None
    value = getattr(model_cfg, "init_from")
    if isinstance(value, str) and value.strip().lower() == INIT_NONE:
        return None
    if not isinstance(value, str) or not value.strip():
        raise InputError(INIT_KEY, "the stage-1 checkpoint this model starts from (a checkpoint file or a training "
                         "work dir)", "none set" if value is None else repr(value),
                         f"--set {INIT_KEY}=WORK_DIR (or =none to train from scratch on purpose)")
    return value


def resolve_init_from(value: str) -> str:
    """The checkpoint file ``model.init_from`` names (a work dir: its latest), as an absolute path."""
    if not os.path.exists(value):
        raise InputError(f"{INIT_KEY} {value}", "an existing checkpoint file or training work dir", "nothing there",
                         f"train stage 1 first (`ddeval train ... --work-dir {value}`) or fix the path")
    if os.path.isdir(value) and WorkDir(value).latest() is None:
        raise InputError(f"{INIT_KEY} {value}", "a work dir with iter_*.pt checkpoints", "none in it",
                         "let stage 1 write a checkpoint first, or name the checkpoint file")
    return os.path.abspath(resolve_checkpoint(value))


def _weights(state: Mapping[str, Any]) -> Dict[str, Any]:
    """The entries of a state dict that are weights (the ``*._extra_state`` temporal caches are left out)."""
    return {k: v for k, v in state.items() if not k.endswith("_extra_state")}


def init_mismatch(own: Mapping[str, Any], state: Mapping[str, Any],
                  new_prefixes: Tuple[str, ...]) -> Tuple[List[str], List[str], List[str], List[str]]:
    """(allowed missing, refused missing, unexpected, mis-shaped descriptions) of loading ``state`` into a model
    whose state dict is ``own``; only keys under ``new_prefixes`` may be missing."""
    own, state = _weights(own), _weights(state)
    missing = sorted(k for k in own if k not in state)
    allowed = [k for k in missing if k.startswith(new_prefixes)]
    refused = [k for k in missing if not k.startswith(new_prefixes)]
    unexpected = sorted(k for k in state if k not in own)
    shapes = [f"{k} checkpoint {list(state[k].shape)} vs model {list(own[k].shape)}" for k in sorted(own)
              if k in state and isinstance(state[k], torch.Tensor) and isinstance(own[k], torch.Tensor)
              and tuple(state[k].shape) != tuple(own[k].shape)]
    return allowed, refused, unexpected, shapes


def load_init_weights(model: nn.Module, path: str, key: str = INIT_KEY) -> Dict[str, Any]:
    """Load the weights of checkpoint ``path`` (resolved, absolute) into ``model`` before training.

    Strict except for the model's new parts: keys under ``model.init_new_prefixes`` (e.g. ``motion_plan_head.``)
    may be missing (they keep their fresh initialisation); any other missing key, any unexpected key and any
    mis-shaped tensor is one :class:`InputError` listing them all. The temporal caches (``*._extra_state``) are
    not loaded: a run starts with empty banks. Returns {"path", "sha256", "iteration", "loaded", "missing"}.
    ``key`` names the setting in the error (``ddeval cache-features`` loads its ``--checkpoint`` the same way).
    """
    obj = load_checkpoint(path)
    state = model_state_from(obj, path)
    prefixes = tuple(getattr(model, "init_new_prefixes", ()))
    allowed, refused, unexpected, shapes = init_mismatch(model.state_dict(), state, prefixes)
    if refused or unexpected or shapes:
        found = (f"missing ({len(refused)}): {_clip(refused)}; unexpected ({len(unexpected)}): {_clip(unexpected)}; "
                 f"mis-shaped ({len(shapes)}): {_clip(shapes)}")
        new = ", ".join(f"{p}*" for p in prefixes) or "none"
        raise InputError(f"{key} {path}", f"weights for every parameter of the model but its new ones ({new})",
                         found, "start from a stage-1 run with the same perception settings (its config is in the "
                         "checkpoint under 'config'), or convert the weights explicitly")
    weights = _weights(state)
    model.load_state_dict(weights, strict=False)
    iteration = obj.get("iteration") if obj.get("format") == FORMAT else None
    return {"path": path, "sha256": sha256_file(path), "iteration": None if iteration is None else int(iteration),
            "loaded": len(weights), "missing": allowed}
