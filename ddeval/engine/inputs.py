"""Declared inputs, enforced: at test time a model sees only the batch fields its `InputSpec` allows.

Every place that runs a model for evaluation (``ddeval test``, ``ddeval cache-features``, the planning-module
benchmark, :func:`restricted_batch` in your own scripts) hands the model ``restricted_batch(batch, model)``
instead of the loader's batch. The model then reads

* the fields every model may read (:data:`ALWAYS_ALLOWED`: bookkeeping, time, pose and calibration);
* the fields of each flag its ``inputs`` sets (:data:`FLAG_FIELDS`; ``camera`` also gives the cached perception
  fields of loader "features", :data:`CAMERA_PREFIXES`).

Any other field the loader put in the batch (the GT future, the CAN-bus status, the command, a training target) is
hidden: it is not in ``keys()`` nor ``in`` the batch, and reading it (``batch[k]``, ``batch.get(k)``) raises
:class:`UndeclaredInputError` (exit 2, one line naming the field, the flag that would allow it and the model class).
Training (``ddeval train``) keeps the whole batch: the losses need their targets. ``cache-features`` passes
``targets=True``: the cache stores the training targets (GT boxes, agent futures, the GT ego future, command and
ego status the planner's losses read) next to the features, so there every known field is readable and only
unknown ones are refused; a perception pass that read a target there would not be caught (the limit of this
guard). At test time the loader-"features" batches are restricted again, so a planner reads a cached target only
when it declares it.
"""
from __future__ import annotations

from typing import Any, Dict, FrozenSet, Iterator, Mapping, Optional

from ddeval.errors import InputError
from ddeval.interfaces import CACHED_FEATURES, GT_PERCEPTION, InputSpec

#: Fields every model may read at test time, whatever its InputSpec: bookkeeping (token, index, sequence starts,
#: scene, sampler step, augmentation record), the timestamp, the lidar pose and the camera calibration.
ALWAYS_ALLOWED: FrozenSet[str] = frozenset({
    "token", "index", "new_sequence", "scene_token", "sampler_step", "aug", CACHED_FEATURES,  # bookkeeping
    GT_PERCEPTION,
    "timestamp",  # float64 seconds
    "T_global", "T_global_inv",  # pose: lidar -> global and back
    "projection_mat", "image_wh", "cam_intrinsic", "focal",  # camera calibration
    "plan_noise",  # start noise a caller hands a stochastic planner (docs/examples): not data
})
#: InputSpec flag -> the batch fields it allows.
FLAG_FIELDS: Dict[str, FrozenSet[str]] = {
    "camera": frozenset({"img"}),
    "ego_status": frozenset({"ego_status"}),
    "command": frozenset({"command", "ego_fut_cmd"}),
    "ego_history": frozenset({"ego_hist_trajs", "ego_hist_masks"}),
    "gt_future": frozenset({"ego_fut_trajs", "ego_fut_masks"}),
}
#: Loader-"features" fields made by stage 1 from the images (``planner_inputs``), and loader-"gt_perception" fields
#: that stand in for them (``percept_*``: the GT perception): allowed with ``camera``.
CAMERA_PREFIXES = ("feature_map_", "det_", "map_", "percept_")
#: Training targets (camera dataset, feature cache): never an input at test time, whatever the flags.
TRAINING_TARGETS: FrozenSet[str] = frozenset({
    "gt_bboxes_3d", "gt_labels_3d", "instance_ids", "agent_fut_trajs", "agent_fut_masks", "agent_fut_offsets",
    "gt_map_labels", "gt_map_pts", "gt_depth", "fut_boxes", "det_indices", "percept_gt_index"})


class UndeclaredInputError(InputError):
    """A model read a batch field its InputSpec does not declare (test time)."""


def flag_of(name: str) -> Optional[str]:
    """The InputSpec flag that allows batch field ``name`` (None: always allowed or no flag allows it)."""
    for flag, fields in FLAG_FIELDS.items():
        if name in fields:
            return flag
    if name.startswith(CAMERA_PREFIXES) and name not in TRAINING_TARGETS:
        return "camera"
    return None


def allowed(name: str, spec: InputSpec, targets: bool = False) -> bool:
    """Whether a model with ``spec`` may read batch field ``name`` (``targets``: every field that is a training
    target of some model too: the TRAINING_TARGETS and every flag's fields, which the planners' losses read)."""
    if name in ALWAYS_ALLOWED or (targets and (name in TRAINING_TARGETS or flag_of(name) is not None)):
        return True
    if name in TRAINING_TARGETS:
        return False
    flag = flag_of(name)
    return flag is not None and bool(getattr(spec, flag, False))


def _refusal(name: str, model_class: str, spec: InputSpec) -> UndeclaredInputError:
    """The one-line error of a read of ``name``: the field, the flag that would allow it, the model class."""
    flag = flag_of(name)
    declared = ", ".join(k for k in FLAG_FIELDS if getattr(spec, k, False)) or "no flag set"
    if flag is None:
        kind = "a training target" if name in TRAINING_TARGETS else "not a model input"
        found, fix = f"a read of it ({kind}: no InputSpec flag allows it at test time)", "see docs/models.md, Inputs"
    else:
        found = f"a read of it without InputSpec({flag}=True)"
        fix = f"declare it in {model_class}.inputs: InputSpec({flag}=True, ...)" + (
            " (an oracle: its numbers are floors, not results)" if flag == "gt_future" else "")
    return UndeclaredInputError(f"model class {model_class} read batch field {name!r} at test time",
                                f"only the fields its InputSpec declares ({declared}) and the always-allowed ones",
                                found, fix)


class RestrictedBatch(Mapping):
    """A read-only view of a batch that shows only the allowed fields and refuses reads of the others."""

    def __init__(self, batch: Mapping[str, Any], spec: InputSpec, model_class: str, targets: bool = False):
        self._batch, self._spec, self._model_class = batch, spec, model_class
        self._visible = {k for k in batch if allowed(k, spec, targets)}

    def __getitem__(self, key: str) -> Any:
        if key in self._visible:
            return self._batch[key]
        if key in self._batch:
            raise _refusal(key, self._model_class, self._spec)
        raise KeyError(key)

    def __contains__(self, key: object) -> bool:
        return key in self._visible

    def __iter__(self) -> Iterator[str]:
        return (k for k in self._batch if k in self._visible)

    def __len__(self) -> int:
        return len(self._visible)


def model_spec(model: Any) -> InputSpec:
    """``model.inputs`` (an InputSpec), or InputError naming the class."""
    spec = getattr(model, "inputs", None)
    if not isinstance(spec, InputSpec):
        raise InputError(f"{type(model).__name__}.inputs", "a ddeval.interfaces.InputSpec", type(spec).__name__,
                         "set `inputs = InputSpec(...)` on the model (docs/models.md)")
    return spec


def restricted_batch(batch: Mapping[str, Any], model: Any, targets: bool = False) -> RestrictedBatch:
    """``batch`` as ``model`` may see it at test time (see the module docstring); ``targets`` lets the training
    targets through too (``cache-features``, which stores them for planner training)."""
    if isinstance(batch, RestrictedBatch):
        return batch
    return RestrictedBatch(batch, model_spec(model), type(model).__qualname__, targets)
