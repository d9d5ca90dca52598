"""The ground-truth-perception track in the engine (``data.loader="gt_perception"``, docs/gt_perception.md): switch
a built model to it before its weights load or train, and say so in the predictions file's ``meta.inputs``."""
from __future__ import annotations

import logging
from typing import Any, Dict, List, Optional

from ddeval.errors import InputError

log = logging.getLogger("ddeval")
LOADER = "gt_perception"


def switch_to_gt_perception(model: Any, data_cfg: Any) -> Optional[List[str]]:
    """On loader "gt_perception": ``model.use_ground_truth_perception()`` (adds its GT instance encoders, freezes the
    rest of perception); returns the names of the parameters that train (None for other loaders)."""
    if data_cfg.loader != LOADER:
        return None
    switch = getattr(model, "use_ground_truth_perception", None)
    if not callable(switch):
        raise InputError(f"data.loader={LOADER!r} with model {type(model).__name__}",
                         "a stage-2 planner that can plan on GT perception (SparseDrive's motion planner, "
                         "DiffusionDrive and their _ego variants)", "a model without use_ground_truth_perception",
                         "use a stage-2 config (configs/tiny_stage2_*.py), or another data.loader for this model")
    names = switch()
    log.info("data.loader='gt_perception': %d tensors train (%d parameters), perception noise: %s", len(names),
             sum(p.numel() for p in model.parameters() if p.requires_grad), data_cfg.perception_noise.summary())
    return names


def perception_inputs(data_cfg: Any, model: Any) -> Dict[str, Any]:
    """What ``meta.inputs`` adds on the GT track: ``perception`` "ground_truth", ``perception_noise`` (the settings)
    and ``image_features`` (what the planner's image features are); nothing for other loaders."""
    if data_cfg.loader != LOADER:
        return {}
    from ddeval.data.gt_perception import perception_record

    return perception_record(data_cfg.perception_noise, str(getattr(model, "gt_image_features", "zeros")))
