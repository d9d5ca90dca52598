"""``ddeval convert-checkpoint``: a released reference checkpoint -> a ddeval weights file, strictly.

``ddeval convert-checkpoint --from {sparsedrive,diffusiondrive} IN.pth --config CONFIG --out OUT.pt [--overwrite]
[--set k=v ...]``

The source is an mmcv-layout file (``{"state_dict": ..., "meta": ..., "optimizer": ...}``) written by the
reference code. Its ``state_dict`` keys are renamed by a prefix map (:data:`LAYOUTS`) onto the model that CONFIG
builds, and the conversion succeeds only when every reference tensor lands on exactly one model tensor of the same
shape and every model tensor is filled. The documented exceptions are the only ones:

* reference keys in ``LAYOUTS[...].dropped`` (SparseDrive and DiffusionDrive: the instance bank's key-point
  generator constant ``head.det_head.instance_bank.anchor_handler.fix_scale``, which the model here does not hold)
  are dropped;
* model entries that are not tensors (``*._extra_state``: the instance banks' and the motion queue's run-time
  caches) are taken from the freshly built model (empty caches), as a fresh training run starts.

Anything else -- reference keys with no model key, model keys nothing fills, different shapes, float vs integer
tensors -- is one :class:`InputError` listing all of them. Float tensors are cast to the model's dtype (fp16 ->
fp32 is exact).

Reading never runs pickled code: the file is read with ``torch.load(weights_only=True)``; only when that refuses
a global (mmcv's ``meta`` may hold numpy scalars or mmcv objects) is it read again with :class:`RestrictedUnpickler`,
which constructs tensors, dtypes, storages and plain containers only and puts an inert :class:`Unconstructed`
placeholder (its class name and arguments, nothing called) wherever another object was. A placeholder inside the
state dict is an error; in ``meta`` it is only recorded. TorchScript archives are refused before that second read.

The output is a ddeval *weights* file (no optimiser, so ``ddeval train --resume`` refuses it)::

    format, format_version   "ddeval.weights", 1
    state_dict               the model's state_dict, model key names (what ``model_state_from`` reads)
    config                   JSON text of the resolved config CONFIG (``ddeval test`` compares it with its own)
    anchors                  JSON text: the anchors are the checkpoint's (kind, count, source sha256)
    converted_from           JSON text: source kind, path, sha256, how it was read, the objects not constructed,
                             mapped / dropped / run-time keys, the layout's assumptions (``Layout.assumptions``),
                             the mmcv meta (non-JSON values as text)
    torch_version, ddeval_version, created

``ddeval test CONFIG --checkpoint OUT.pt`` and ``model.init_from`` read it through
:func:`ddeval.engine.checkpoint.model_state_from` and load it strictly. The model is built for the conversion with
the config's ``pretrained`` and ``*_anchors`` file fields set to None: every tensor those files would give is
replaced by the checkpoint's, so they need not exist here; the stored config keeps them unchanged.
"""
from __future__ import annotations

import _compat_pickle
import argparse
import dataclasses
import json
import logging
import os
import pickle
import time
import types
import zipfile
from collections import Counter, OrderedDict
from dataclasses import dataclass, field
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import torch

from ddeval import __version__
from ddeval.argtypes import check_input_file, check_output_file
from ddeval.config import config_to_dict, load_config
from ddeval.engine.checkpoint import load_model_strict
from ddeval.errors import InputError
from ddeval.fileio import atomic_write, sha256_file

log = logging.getLogger("ddeval")

WEIGHTS_FORMAT = "ddeval.weights"
WEIGHTS_FORMAT_VERSION = 1
SHOWN = 10  # keys listed per kind of difference in an error


# ------------------------------------------------------------------------------------------------ layouts
@dataclass(frozen=True)
class Layout:
    """How a reference code base names its tensors: ``prefixes`` (reference prefix -> model prefix, tried in
    order), ``dropped`` (reference keys with no counterpart here, by design), ``stage_prefixes`` (reference
    prefix -> the stage that adds it, for the error hints), ``assumptions`` (what the names and shapes cannot
    check about a tensor's meaning: recorded in the output's provenance)."""

    name: str
    prefixes: Tuple[Tuple[str, str], ...]
    dropped: Tuple[str, ...] = ()
    stage_prefixes: Tuple[Tuple[str, str], ...] = ()
    assumptions: Tuple[str, ...] = ()

    def model_key(self, ref_key: str) -> Optional[str]:
        """The model key a reference key maps to (None: no prefix of the map fits)."""
        for ref, ours in self.prefixes:
            if ref_key.startswith(ref):
                return ours + ref_key[len(ref):]
        return None

    def reference_key(self, model_key: str) -> Optional[str]:
        """The inverse map (None: no prefix of the map fits)."""
        for ref, ours in self.prefixes:
            if model_key.startswith(ours):
                return ref + model_key[len(ours):]
        return None


#: SparseDrive (swc-17/SparseDrive; DiffusionDrive's perception is the same): the mmdet3d detector holds
#: ``img_backbone``, ``img_neck``, ``depth_branch`` and a ``head`` with ``det_head``, ``map_head`` (stage 1) and
#: ``motion_plan_head`` (stage 2); below those prefixes the module names here are the reference's.
SPARSEDRIVE = Layout(
    name="sparsedrive",
    prefixes=(("img_backbone.", "backbone."), ("img_neck.", "neck."), ("depth_branch.", "depth_net."),
              ("head.det_head.", "det_head."), ("head.map_head.", "map_head."),
              ("head.motion_plan_head.", "motion_plan_head.")),
    dropped=("head.det_head.instance_bank.anchor_handler.fix_scale",),
    stage_prefixes=(("head.motion_plan_head.", "stage 2"),),
)

#: DiffusionDrive (hustvl/DiffusionDrive, nuScenes branch): SparseDrive's detector with its own ``motion_plan_head``
#: (``interact_layers``, ``diff_layers``, ``plan_pos_encoder``, ``time_mlp``; the names here are the reference's), so
#: the same prefixes and the same dropped constant; its stage 1 is SparseDrive's (convert that with either name).
DIFFUSIONDRIVE = dataclasses.replace(
    SPARSEDRIVE, name="diffusiondrive",
    assumptions=("head.motion_plan_head.diff_layers.*.weights_fc (8 groups x 4 levels x 30 key points): the 30 "
                 "trajectory key points taken waypoint-major (waypoint 0 at its 5 heights, then waypoint 1, ...); "
                 "the state dict's shapes cannot tell this from height-major (docs/diffusiondrive.md)",))

LAYOUTS: Dict[str, Layout] = {"sparsedrive": SPARSEDRIVE, "diffusiondrive": DIFFUSIONDRIVE}


# ------------------------------------------------------------------------------------------------ key matching
@dataclass
class KeyMatch:
    """The outcome of matching reference tensors (key -> shape) with a model's state dict.

    mapping: reference key -> model key, same shape. dropped: reference keys of ``Layout.dropped``.
    unmatched: reference keys with no model key. unfilled: model tensor keys no reference key fills.
    runtime: model entries that are not tensors (filled from the fresh model). mis_shaped: (reference key,
    model key, reference shape, model shape). collisions: model keys that several reference keys map onto.
    """

    mapping: Dict[str, str] = field(default_factory=dict)
    dropped: List[str] = field(default_factory=list)
    unmatched: List[str] = field(default_factory=list)
    unfilled: List[str] = field(default_factory=list)
    runtime: List[str] = field(default_factory=list)
    mis_shaped: List[Tuple[str, str, Tuple[int, ...], Tuple[int, ...]]] = field(default_factory=list)
    collisions: List[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not (self.unmatched or self.unfilled or self.mis_shaped or self.collisions)

    def counts(self, total: int) -> str:
        return (f"{len(self.mapping)} of {total} reference tensors mapped, {len(self.dropped)} dropped, "
                f"{len(self.unmatched)} unmatched; {len(self.unfilled)} model tensors unfilled; "
                f"{len(self.mis_shaped)} shape mismatches")


def match_keys(reference: Mapping[str, Sequence[int]], model: Mapping[str, Any], layout: Layout) -> KeyMatch:
    """Match reference ``key -> shape`` onto a model state dict (``key -> tensor``; non-tensor entries are
    run-time state). Works on a manifest's shapes as on a loaded checkpoint's."""
    m = KeyMatch()
    tensors = {k: tuple(v.shape) for k, v in model.items() if isinstance(v, torch.Tensor)}
    m.runtime = sorted(k for k in model if k not in tensors)
    targets: Dict[str, List[str]] = {}
    for ref_key, shape in reference.items():
        if ref_key in layout.dropped:
            m.dropped.append(ref_key)
            continue
        ours = layout.model_key(ref_key)
        if ours is None or ours not in tensors:
            m.unmatched.append(ref_key)
            continue
        targets.setdefault(ours, []).append(ref_key)
        if tuple(shape) != tensors[ours]:
            m.mis_shaped.append((ref_key, ours, tuple(shape), tensors[ours]))
        else:
            m.mapping[ref_key] = ours
    m.collisions = sorted(k for k, refs in targets.items() if len(refs) > 1)
    m.unfilled = sorted(k for k in tensors if k not in targets)
    return m


def _listing(keys: Sequence[str]) -> str:
    """Up to SHOWN keys, then the count per two-component module of the rest."""
    if not keys:
        return "none"
    shown = ", ".join(keys[:SHOWN])
    rest = keys[SHOWN:]
    if not rest:
        return shown
    groups = Counter(".".join(k.split(".")[:2]) for k in rest)
    return shown + " and " + ", ".join(f"{n} more under {g}" for g, n in sorted(groups.items()))


def _stage_hint(m: KeyMatch, layout: Layout) -> str:
    """What to do when the checkpoint and the config are of different stages."""
    for ref_prefix, stage in layout.stage_prefixes:
        ours = layout.model_key(ref_prefix) or ""
        if m.unmatched and all(k.startswith(ref_prefix) for k in m.unmatched) and not m.unfilled:
            return (f"the checkpoint is a {stage} model (its {ref_prefix}* tensors have no place in this model): "
                    f"convert it with a {stage} config")
        if m.unfilled and all(k.startswith(ours) for k in m.unfilled) and not m.unmatched:
            return (f"the checkpoint has no {ref_prefix}* tensors (an earlier stage): convert it with that stage's "
                    f"config and give the result to the {stage} config's model.init_from")
    return ("build the model with the reference-size config of the same model and stage (configs/), or check "
            "that the file is a released checkpoint of that model")


def mismatch_error(path: str, m: KeyMatch, layout: Layout, config_path: str, total: int) -> InputError:
    """One InputError with every difference."""
    shapes = [f"{r} {list(a)} vs {o} {list(b)}" for r, o, a, b in m.mis_shaped]
    found = (f"{m.counts(total)}: unmatched reference keys ({len(m.unmatched)}): {_listing(m.unmatched)}; "
             f"unfilled model keys ({len(m.unfilled)}): {_listing(m.unfilled)}; shape mismatches "
             f"({len(m.mis_shaped)}): {_listing(shapes)}")
    if m.collisions:
        found += f"; model keys filled twice ({len(m.collisions)}): {_listing(m.collisions)}"
    return InputError(f"--from {layout.name} {path}", f"a {layout.name} checkpoint whose tensors map one to one "
                      f"onto the model of {config_path}", found, _stage_hint(m, layout))


# ------------------------------------------------------------------------------------------------ safe reading
class Unconstructed:
    """Stands in for an object of a class the restricted reader does not import: records the class name, the
    arguments and the state pickle gave it; nothing is called."""

    qualified_name = "?"

    def __new__(cls, *args: Any, **kwargs: Any) -> "Unconstructed":
        obj = object.__new__(cls)
        obj.args, obj.kwargs, obj.state, obj.items = args, kwargs, None, []
        return obj

    def __init__(self, *args: Any, **kwargs: Any):
        pass

    def __setstate__(self, state: Any) -> None:
        self.state = state

    def append(self, item: Any) -> None:
        self.items.append(item)

    def extend(self, items: Any) -> None:
        self.items.extend(items)

    def __setitem__(self, key: Any, value: Any) -> None:
        self.items.append((key, value))

    def __repr__(self) -> str:
        return f"<{self.qualified_name}, not constructed>"


_TENSOR_REBUILDERS = ("_rebuild_tensor", "_rebuild_tensor_v2", "_rebuild_tensor_v3", "_rebuild_parameter",
                      "_rebuild_parameter_with_state")
_PLAIN = {("collections", "OrderedDict"): OrderedDict, ("torch", "Size"): torch.Size,
          ("torch", "device"): torch.device, ("builtins", "set"): set, ("builtins", "frozenset"): frozenset,
          ("builtins", "complex"): complex, ("builtins", "bytearray"): bytearray}


class RestrictedUnpickler(pickle.Unpickler):
    """An Unpickler that resolves only tensor rebuild functions, dtypes, ``torch.Size`` / ``device``, ordered
    dicts, sets, complex and bytes; every other global becomes a fresh :class:`Unconstructed` subclass (listed in
    ``not_constructed``, by name). Storage classes are resolved by ``torch.load`` itself before this is asked."""

    not_constructed: set = set()  # replaced per reader

    def find_class(self, module: str, name: str) -> Any:
        # protocol 2 (torch.save's) writes Python 2 names (__builtin__.set, commands.check_call): read them as the
        # Python 3 ones, as pickle's own find_class does
        if (module, name) in _compat_pickle.NAME_MAPPING:
            module, name = _compat_pickle.NAME_MAPPING[(module, name)]
        module = _compat_pickle.IMPORT_MAPPING.get(module, module)
        if (module, name) in _PLAIN:
            return _PLAIN[(module, name)]
        if module == "torch._utils" and name in _TENSOR_REBUILDERS:
            return getattr(torch._utils, name)
        if module == "_codecs" and name == "encode":  # how protocol 2 stores bytes
            import codecs

            return codecs.encode
        if module == "torch" and isinstance(getattr(torch, name, None), torch.dtype):
            return getattr(torch, name)
        qualified = f"{module}.{name}"
        self.not_constructed.add(qualified)
        return type(name, (Unconstructed,), {"qualified_name": qualified, "__module__": __name__})


def _restricted_module(found: set) -> types.ModuleType:
    """A stand-in for the ``pickle`` module (what ``torch.load(pickle_module=...)`` needs) using
    :class:`RestrictedUnpickler` and adding the names of the classes it did not construct to ``found``."""
    module = types.ModuleType("ddeval_restricted_pickle")

    class Unpickler(RestrictedUnpickler):
        not_constructed = found

    module.Unpickler = Unpickler  # type: ignore[attr-defined]
    module.load = lambda f, **kw: Unpickler(f, **kw).load()  # type: ignore[attr-defined]
    return module


def _is_torchscript(path: str) -> bool:
    if not zipfile.is_zipfile(path):
        return False
    with zipfile.ZipFile(path) as z:
        return any(n.endswith("constants.pkl") or "/code/" in n for n in z.namelist())


@dataclass
class SourceFile:
    """A read reference checkpoint: the state dict, mmcv's meta, how it was read."""

    state_dict: Dict[str, torch.Tensor]
    meta: Any
    read_with: str
    not_constructed: List[str]


def read_reference(path: str) -> SourceFile:
    """Read an mmcv-layout (or bare) reference checkpoint without running pickled code (see the module doc)."""
    what = f"--from checkpoint {path}"
    found: set = set()
    read_with = "torch.load(weights_only=True)"
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if "Unsupported global" not in str(exc):
            raise InputError(what, "a torch checkpoint (mmcv layout)", f"a file torch cannot read safely "
                             f"({' '.join(str(exc).split())[:200]})") from None
        if _is_torchscript(path):
            raise InputError(what, "a torch checkpoint (mmcv layout)", "a TorchScript archive",
                             "pass the released .pth checkpoint") from None
        read_with = "restricted unpickler (weights_only refused a global)"
        try:
            obj = torch.load(path, map_location="cpu", weights_only=False, pickle_module=_restricted_module(found))
        except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, TypeError, AttributeError) as exc2:
            raise InputError(what, "a torch checkpoint (mmcv layout)", f"a file that cannot be read without "
                             f"running its code ({type(exc2).__name__}: {' '.join(str(exc2).split())[:200]})") \
                from None
    except (RuntimeError, EOFError, ValueError, OSError, UnicodeDecodeError) as exc:
        raise InputError(what, "a torch checkpoint (mmcv layout)",
                         f"{type(exc).__name__}: {' '.join(str(exc).split())[:200]}") from None
    if isinstance(obj, Mapping) and isinstance(obj.get("state_dict"), Mapping):
        state, meta = dict(obj["state_dict"]), obj.get("meta")
    elif isinstance(obj, Mapping) and obj and all(isinstance(v, torch.Tensor) for v in obj.values()):
        state, meta = dict(obj), None
    else:
        keys = sorted(map(str, obj))[:8] if isinstance(obj, Mapping) else type(obj).__name__
        raise InputError(what, "{'state_dict': {...}, 'meta': ...} (mmcv's save_checkpoint) or a bare state dict",
                         f"{keys}", "pass the released .pth checkpoint")
    bad = sorted(str(k) for k, v in state.items() if not isinstance(k, str) or not isinstance(v, torch.Tensor))
    if bad:
        raise InputError(what, "a state_dict of tensors", f"{len(bad)} entries that are not tensors: "
                         f"{_listing(bad)}", "pass the released .pth checkpoint")
    if state and all(k.startswith("module.") for k in state):  # saved from a DDP wrapper without unwrapping
        state = {k[len("module."):]: v for k, v in state.items()}
    return SourceFile(state, meta, read_with, sorted(found))


def _jsonable(value: Any) -> Any:
    """mmcv meta as JSON: containers kept, numbers and text kept, anything else as its repr."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        return [_jsonable(v) for v in value]
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, torch.Tensor):
        return value.tolist() if value.numel() <= 16 else f"tensor {list(value.shape)}"
    return repr(value)


# ------------------------------------------------------------------------------------------------ conversion
def build_for_conversion(model_config: Any) -> torch.nn.Module:
    """The model of ``model_config`` with its ``pretrained`` and ``*_anchors`` file fields set to None (the
    checkpoint replaces every tensor they would fill)."""
    if dataclasses.is_dataclass(model_config):
        skip = {f.name: None for f in dataclasses.fields(model_config)
                if (f.name == "pretrained" or f.name.endswith("_anchors"))
                and isinstance(getattr(model_config, f.name), str)}
        model_config = dataclasses.replace(model_config, **skip)
    return model_config.build()


def convert_state(source: Mapping[str, torch.Tensor], model: torch.nn.Module, layout: Layout, path: str,
                  config_path: str) -> Tuple[Dict[str, Any], KeyMatch]:
    """The model's state dict filled from ``source`` (reference names), and the match; raises the one
    InputError of :func:`mismatch_error` unless the match is exact."""
    own = model.state_dict()
    m = match_keys({k: tuple(v.shape) for k, v in source.items()}, own, layout)
    wrong_kind = []
    for ref_key, ours in m.mapping.items():
        if source[ref_key].is_floating_point() != own[ours].is_floating_point():
            wrong_kind.append((ref_key, ours, str(source[ref_key].dtype), str(own[ours].dtype)))
    if not m.ok or wrong_kind:
        err = mismatch_error(path, m, layout, config_path, len(source))
        if wrong_kind:
            kinds = [f"{r} {a} vs {o} {b}" for r, o, a, b in wrong_kind]
            raise InputError(err.what, err.expected, f"{err.found}; float vs integer ({len(kinds)}): "
                             f"{_listing(kinds)}", err.fix)
        raise err
    state: Dict[str, Any] = {}
    by_model = {ours: ref for ref, ours in m.mapping.items()}
    for key, value in own.items():
        if key in by_model:
            tensor = source[by_model[key]]
            state[key] = tensor.detach().to(value.dtype).contiguous()
        else:
            state[key] = value  # run-time state of the fresh model
    return state, m


def convert(layout_name: str, in_path: str, config_path: str, out_path: str, overrides: Sequence[str] = (),
            overwrite: bool = False) -> Dict[str, Any]:
    """Convert ``in_path`` for the model of ``config_path`` and write ``out_path``; returns a summary."""
    layout = LAYOUTS[layout_name]
    check_input_file(in_path, "--from checkpoint", f"pass a released {layout_name} .pth file")
    check_output_file(out_path, "--out", overwrite)
    experiment = load_config(config_path, overrides)
    if not hasattr(experiment, "model"):
        raise InputError(f"--config {config_path}", "`config = Experiment(model=...)`",
                         f"a {type(experiment).__name__} without 'model'")
    src = read_reference(in_path)
    if src.not_constructed:
        log.warning("%s: weights_only refused its meta; read with the restricted unpickler, these objects were "
                    "not constructed: %s", in_path, ", ".join(src.not_constructed))
    model = build_for_conversion(experiment.model)
    state, m = convert_state(src.state_dict, model, layout, in_path, config_path)
    load_model_strict(model, state, f"converted {in_path}")
    loaded = model.state_dict()
    changed = [k for k, v in state.items() if isinstance(v, torch.Tensor) and not torch.equal(loaded[k], v)]
    if changed:  # cannot happen with load_state_dict; a guard against a future model that rewrites tensors
        raise RuntimeError(f"tensors changed by load_state_dict: {changed[:5]}")
    sha = sha256_file(in_path)
    anchors = {kind: {"kind": kind, "k": meta.get("k") if isinstance(meta, dict) else None,
                      "source": f"reference checkpoint {os.path.basename(in_path)}", "checkpoint_sha256": sha}
               for kind, meta in (getattr(model, "anchor_metadata", None) or {}).items()}
    provenance = {"source": layout.name, "path": os.path.abspath(in_path), "sha256": sha,
                  "read_with": src.read_with, "not_constructed": src.not_constructed,
                  "mapped": len(m.mapping), "reference_tensors": len(src.state_dict), "dropped": m.dropped,
                  "runtime_state_from_fresh_model": m.runtime, "assumptions": list(layout.assumptions),
                  "meta": _jsonable(src.meta)}
    obj = {"format": WEIGHTS_FORMAT, "format_version": WEIGHTS_FORMAT_VERSION, "state_dict": state,
           "config": json.dumps(config_to_dict(experiment), sort_keys=True),
           "anchors": json.dumps(anchors, sort_keys=True), "converted_from": json.dumps(provenance, sort_keys=True),
           "torch_version": str(torch.__version__), "ddeval_version": __version__, "created": time.time()}
    atomic_write(out_path, lambda f: torch.save(obj, f), overwrite=overwrite)
    n_params = sum(p.numel() for p in model.parameters())
    return {"out": out_path, "mapped": len(m.mapping), "reference_tensors": len(src.state_dict),
            "dropped": m.dropped, "runtime": m.runtime, "model_tensors": len(state) - len(m.runtime),
            "parameters": n_params, "sha256": sha, "read_with": src.read_with, "model": type(model).__name__,
            "assumptions": list(layout.assumptions)}


# ------------------------------------------------------------------------------------------------ CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``ddeval convert-checkpoint``."""
    p.add_argument("checkpoint", metavar="IN", help="the released checkpoint (.pth, mmcv layout)")
    p.add_argument("--from", dest="source", required=True, choices=sorted(LAYOUTS),
                   help="the code base that wrote IN (its tensor names)")
    p.add_argument("--config", required=True, help="ddeval config of the same model (e.g. "
                   "configs/sparsedrive_small_stage1.py, configs/diffusiondrive_small_stage2.py); the output loads "
                   "into the model it builds")
    p.add_argument("--out", required=True, help="ddeval weights file to write (.pt)")
    p.add_argument("--overwrite", action="store_true", help="replace --out if it exists")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config field (repeatable), as for `ddeval test`")


def run(args: argparse.Namespace) -> int:
    """``ddeval convert-checkpoint``: convert, then print one line of counts."""
    s = convert(args.source, args.checkpoint, args.config, args.out, args.set, args.overwrite)
    print(f"wrote {s['out']}: {s['model']} {s['model_tensors']} tensors ({s['parameters']:,} parameters) from "
          f"{s['mapped']} of {s['reference_tensors']} reference tensors ({len(s['dropped'])} dropped: "
          f"{', '.join(s['dropped']) or 'none'}; {len(s['runtime'])} run-time states from the fresh model); "
          f"source sha256 {s['sha256']}; read with {s['read_with']}"
          + "".join(f"; assumed: {a}" for a in s["assumptions"]))
    return 0
