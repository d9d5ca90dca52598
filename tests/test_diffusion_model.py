"""DiffusionDrivePlanner (tiny config): one Prediction per frame with plan (top-1 after rescoring), every mode as
candidates / scores, detection, map, motion; the training losses; the start noise is reproducible from the global
seed after reset and can be passed in; the schedule is a test-time setting; a stage-1 state dict loads; the
reference-size model has every tensor of the released one."""
import dataclasses
import json
import os
from collections import OrderedDict
from pathlib import Path

import torch

from ddeval.config import load_config
from ddeval.engine.convert_checkpoint import SPARSEDRIVE, build_for_conversion, match_keys
from engine_utils import ROOT, torch_threads
from test_motion_planning_model import _batch, tiny

TINY = os.path.join(ROOT, "configs", "tiny_stage2_diffusion.py")


BATCH = _batch()  # the images are drawn once: the seeds below change only the start noise


def _infer(model, seed, **fields):
    model.reset()
    torch.manual_seed(seed)  # what `ddeval test` does after each scene's reset (scene_seed)
    return model({**BATCH, **fields})


def test_tiny_planner_infer_noise_and_loss():
    exp = tiny(TINY, "model.n_infer=8")
    with torch_threads(1):
        torch.manual_seed(0)
        model = exp.model.build().eval()
        assert model.tasks == ("planning", "detection", "map", "motion") and model.inputs.command
        pred = _infer(model, 5)
        assert pred.plan.plan.shape == (1, 6, 2) and pred.plan.candidates.shape == (1, 8, 6, 2)
        assert pred.plan.scores.shape == (1, 8) and ((pred.plan.scores > 0) & (pred.plan.scores < 1)).all()
        assert torch.equal(pred.plan.plan[0], pred.plan.candidates[0, pred.plan.extras["mode"][0]])
        assert pred.plan.extras["anchor_index"].tolist() == [0, 1, 2, 3, 4, 5, 0, 1]
        assert pred.extras["motion"][0]["trajectories"].shape == (60, 6, 12, 2)
        same, other = _infer(model, 5), _infer(model, 6)
        assert torch.equal(same.plan.candidates, pred.plan.candidates)
        assert not torch.equal(other.plan.extras["noise"], pred.plan.extras["noise"])
        given = _infer(model, 6, plan_noise=pred.plan.extras["noise"])  # the noise itself: seed no longer matters
        assert torch.equal(given.plan.candidates, pred.plan.candidates)
        model.train()
        losses = model(_batch())
        names = {"loss_motion_cls_0", "loss_motion_reg_0", "loss_plan_status_0", "loss_diff_cls_0", "loss_diff_reg_0",
                 "loss_diff_cls_1", "loss_diff_reg_1"}
        assert names <= set(losses) and not any(k.startswith("loss_plan_cls") for k in losses)
        assert all(torch.isfinite(v) for v in losses.values())
        sum(losses.values()).backward()
        assert model.motion_plan_head.diff_layers[0].output_proj.weight.grad is not None


def test_schedule_is_a_test_time_setting_and_stage1_weights_load():
    with torch_threads(1):
        torch.manual_seed(0)
        trained = tiny(TINY).model.build()
        ddim = tiny(TINY, "model.schedule=ddim", "model.steps=3", "model.n_infer=12").model.build()
        ddim.load_state_dict(trained.state_dict())  # strict: the schedule owns no parameter
        head = ddim.motion_plan_head
        assert head.schedule.labels == (8, 5, 2) and head.n_infer == 12
        pred = _infer(ddim.eval(), 0)
        assert pred.plan.candidates.shape == (1, 12, 6, 2)
        stage1 = load_config(os.path.join(ROOT, "configs", "tiny_stage1.py")).model
        stage1 = dataclasses.replace(stage1, num_map_temp_instances=3).build()
        missing, unexpected = trained.load_state_dict(stage1.state_dict(), strict=False)
        assert not unexpected and missing and all(k.startswith("motion_plan_head.") for k in missing)


def test_reference_size_model_maps_onto_the_released_state_dict():
    """configs/diffusiondrive_small_stage2.py: every tensor of the released model (1,434) has its counterpart with
    the same shape under the SparseDrive converter's prefixes, but the one constant that layout drops; 129 fewer
    parameters, the det head's key-point constants (buffers here, docs/checkpoints.md)."""
    with torch_threads(1):
        model = build_for_conversion(load_config(os.path.join(ROOT, "configs", "diffusiondrive_small_stage2.py")).model)
    manifest = json.loads((Path(ROOT) / "tests" / "data" / "reference_checkpoints"
                           / "diffusiondrive_small_stage2.json").read_text())
    both = {**manifest["params"], **manifest["buffers"]}
    shapes = OrderedDict((k, tuple(both[k])) for k in manifest["state_dict_key_order"])
    m = match_keys(shapes, model.state_dict(), SPARSEDRIVE)
    assert (len(shapes), len(m.mapping), m.mis_shaped, m.unmatched, m.unfilled) == (1434, 1433, [], [], [])
    assert m.dropped == ["head.det_head.instance_bank.anchor_handler.fix_scale"]
    assert sum(p.numel() for p in model.parameters()) == manifest["total_params"] - 129


def test_ego_anchor_speed_reaches_the_queue_and_declares_the_ego_status_input():
    with torch_threads(1):
        model = load_config(TINY, ["model.ego_anchor_speed=can_bus"]).model.build()
        assert model.motion_plan_head.instance_queue.ego_anchor_speed == "can_bus" and model.inputs.ego_status
        plain = load_config(TINY).model.build()
    assert plain.motion_plan_head.instance_queue.ego_anchor_speed == "predicted" and not plain.inputs.ego_status
    assert plain.motion_plan_head.num_modes == 6 and model.feature_levels == tuple((i, (0, 1, 2, 3, 4, 5))
                                                                                  for i in range(4))


def test_ego_status_embed_reaches_the_diffusion_planners_queue():
    with torch_threads(1):
        model = load_config(TINY, ["model.ego_status_embed=true"]).model.build()
    assert model.motion_plan_head.instance_queue.ego_status_encoder is not None and model.inputs.ego_status
    ego = load_config(os.path.join(ROOT, "configs", "tiny_stage2_diffusiondrive_ego.py")).model
    assert (ego.ego_status_embed, ego.ego_anchor_speed, type(ego).__name__) == (True, "can_bus", "DiffusionDriveConfig")
