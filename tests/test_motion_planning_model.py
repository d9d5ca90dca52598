"""SparseDrivePlanner (tiny config): one Prediction per frame with plan, candidates, detection, map and motion; the
training losses; the GT command picks the plan row; anchor files are shape-checked; a stage-1 state dict loads."""
import dataclasses
import os

import numpy as np
import pytest
import torch

from ddeval.anchors.io import save_anchors
from ddeval.config import load_config
from ddeval.errors import InputError
from engine_utils import ROOT, torch_threads
from test_sparse_perception_model import _fake_batch

TINY = os.path.join(ROOT, "configs", "tiny_stage2.py")
#: The stage-2 unit tests' frames are 176 x 64, half the tiny configs' 352 x 128 (a model call takes a third of the
#: CPU: 0.32 s against 1.04 for tiny_stage2 in eval, 2026-12-24), so the ego query pools a 2 x 6 stride-32 map
W, H = 176, 64
SMALL_INPUT = ("model.ego_feature_map_scale=(2,6)",)


def tiny(config: str = TINY, *overrides: str):
    """The experiment of a tiny stage-2 config for `_batch`'s frames, with ``overrides``."""
    return load_config(config, [*SMALL_INPUT, *overrides])


def _batch(t=0.0):
    b = _fake_batch(w=W, h=H, t=t)
    b.update({"command": torch.tensor([2]), "ego_status": torch.ones(1, 10),
              "ego_fut_trajs": torch.stack([torch.zeros(6), torch.arange(1.0, 7.0)], -1)[None],
              "ego_fut_masks": torch.ones(1, 6), "agent_fut_offsets": [torch.ones(1, 12, 2)],
              "agent_fut_masks": [torch.ones(1, 12)]})
    return b


def test_tiny_planner_infer_and_loss():
    exp = tiny()
    with torch_threads(1):
        torch.manual_seed(0)
        model = exp.model.build().eval()
        assert model.tasks == ("planning", "detection", "map", "motion") and model.inputs.command
        for t in (0.0, 0.5):
            pred = model(_batch(t))
        assert pred.plan.plan.shape == (1, 6, 2) and pred.plan.candidates.shape == (1, 6, 6, 2)
        assert pred.plan.scores.shape == (1, 6) and pred.detection[0].boxes.shape == (60, 9)
        motion = pred.extras["motion"][0]
        assert motion["trajectories"].shape == (60, 6, 12, 2) and motion["probabilities"].shape == (60, 6)
        assert model.motion_plan_head.instance_queue.ego_period.tolist() == [[2]]
        all_c = pred.plan.extras["all_candidates"]
        assert torch.equal(pred.plan.candidates, all_c[:, 2])  # the straight row (command 2)
        assert any(torch.equal(pred.plan.plan[0], c) for c in pred.plan.candidates[0])
        model.reset()
        assert model.motion_plan_head.instance_queue.period is None
        model.train()
        losses = model(_batch())
        names = {"loss_motion_cls_0", "loss_motion_reg_0", "loss_plan_cls_0", "loss_plan_reg_0", "loss_plan_status_0"}
        assert names <= set(losses) and all(torch.isfinite(v) for v in losses.values())
        sum(losses.values()).backward()
        assert model.motion_plan_head.layers[-1].plan_reg_branch[0].weight.grad is not None


def test_anchor_files_are_shape_checked_and_stage1_weights_load(tmp_path):
    exp = tiny()
    meta = {"format_version": 1, "frame": "lidar", "dt": 0.5, "horizon": 6, "groups": None, "source": "test",
            "source_sha256": "", "seed": 0, "n_init": 1, "inertia": 0.0, "counts": [], "ddeval_version": "test"}
    bad = save_anchors(tmp_path / "kmeans_plan_4.npz", np.zeros((3, 4, 6, 2)), dict(meta, kind="plan", k=4,
                                                                                  shape=[3, 4, 6, 2]))
    with pytest.raises(InputError, match=r"plan anchors .*expected shape \(3, 6, 6, 2\), found shape \(3, 4, 6, 2\)"):
        dataclasses.replace(exp.model, plan_anchors=str(bad)).build()
    with torch_threads(1):
        torch.manual_seed(0)
        planner = exp.model.build()
        stage1 = load_config(os.path.join(ROOT, "configs", "tiny_stage1.py")).model
        stage1 = dataclasses.replace(stage1, num_map_temp_instances=3).build()
        missing, unexpected = planner.load_state_dict(stage1.state_dict(), strict=False)
        assert not unexpected and missing and all(k.startswith("motion_plan_head.") for k in missing)
