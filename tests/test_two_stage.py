"""Two-stage training (issue #12): `model.init_from` loads a stage-1 run into the stage-2 planner strictly (only
`motion_plan_head.*` may be missing), is refused when unset, is recorded (sha256) in every stage-2 checkpoint and
in the predictions file, and is not applied again on resume (which stays exact); `ddeval test` runs perception
once per frame and writes the motion rows aligned with the written boxes; the test RNG is seeded per scene."""
from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest
import torch
from engine_utils import ROOT, torch_threads

from ddeval.config import load_config
from ddeval.engine import checkpoint as ck
from ddeval.engine.distributed import DistContext
from ddeval.engine.loaders import build_source, scene_batches
from ddeval.engine.seeding import scene_seed
from ddeval.engine.test import predict, run_test
from ddeval.engine.train import train
from ddeval.engine.train_log import read_jsonl
from ddeval.errors import InputError
from ddeval.fileio import sha256_file
from ddeval.interfaces import DrivingModel, InputSpec, PlanOutput

STAGE1 = os.path.join(ROOT, "configs", "tiny_stage1.py")
STAGE2 = os.path.join(ROOT, "configs", "tiny_stage2.py")
#: The perception of both stages, reduced (0.2 s per stage-1 iteration on one core).
SMALL = ["model.embed_dims=32", "model.det_encoder_dims=(16,4,4,8)", "model.num_det_anchors=24",
         "model.num_det_temp_instances=12", "model.det_num_output=24", "model.num_map_anchors=6",
         "data.input_size=(176,64)", "data.batch_size=2", "train.deterministic=True", "train.warmup_iters=1",
         "train.log_interval=1", "train.checkpoint_interval=1"]
HEAD = ["model.ego_feature_map_scale=(2,6)", "model.num_det=12"]
#: For the engine tests (resume, processes): stem and layer1-3 frozen, so backward skips the costly high-resolution
#: convolutions (an 8-iteration reduced stage-1 run: 19.0 s of CPU against 28.2 s, startup included, 2026-12-23);
#: layer4 still trains, so backbone weights and their optimizer state still travel through checkpoints and DDP.
FROZEN = ["model.frozen_stages=3"]


def _stage2(infos: str, *extra: str):
    return load_config(STAGE2, SMALL + HEAD + [f"data.infos_dir={infos}", *extra])


@pytest.fixture(scope="module")
def stage2(infos, small_stage1, tmp_path_factory):
    """A stage-2 run of 2 iterations from `small_stage1` (checkpoints after 1 and 2)."""
    wd = str(tmp_path_factory.mktemp("stage2") / "s2")
    with torch_threads(1):
        train(_stage2(infos, f"model.init_from={small_stage1}", "train.iterations=2"), wd, device="cpu", progress=False)
    return wd


def test_init_from_loads_perception_and_only_the_head_is_new(infos, small_stage1, stage2):
    path = ck.WorkDir(small_stage1).latest()
    s1 = {k: v for k, v in torch.load(path, weights_only=True)["model"].items() if not k.endswith("_extra_state")}
    model = _stage2(infos).model.build()
    head = {k: v.clone() for k, v in model.state_dict().items() if k.startswith("motion_plan_head.")
            and not k.endswith("_extra_state")}
    info = ck.load_init_weights(model, path)
    assert info["missing"] == sorted(head) and len(head) > 100 and info["loaded"] == len(s1) > 200
    assert info["iteration"] == 1 and info["sha256"] == sha256_file(path) and info["path"] == path
    now = model.state_dict()
    assert all(torch.equal(now[k], v) for k, v in s1.items()) and all(torch.equal(now[k], v) for k, v in head.items())
    record = read_jsonl(os.path.join(stage2, "log.jsonl"), "init_from")[0]  # what `ddeval train` logged
    assert record["missing"] == sorted(head) and record["sha256"] == info["sha256"] and record["iter"] == 0


def test_init_from_refuses_other_mismatches(infos, small_stage1, tmp_path):
    state = torch.load(ck.WorkDir(small_stage1).latest(), weights_only=True)["model"]
    model = _stage2(infos).model.build()
    gone = sorted(k for k in state if k.startswith("det_head.") and not k.endswith("_extra_state"))[0]
    dropped = {k: v for k, v in state.items() if k != gone}
    extra = dict(state, **{"old_head.weight": torch.zeros(3)})
    wide = load_config(STAGE1, SMALL[1:] + ["model.embed_dims=64", "model.det_encoder_dims=(32,8,8,16)"]).model
    cases = {f"missing (1): {gone};": dropped, "unexpected (1): old_head.weight": extra,
             "mis-shaped": wide.build().state_dict()}
    for needle, bad in cases.items():
        path = str(tmp_path / "bad.pt")
        torch.save(bad, path)
        with pytest.raises(InputError, match=r"^model\.init_from .*bad\.pt: expected weights for every parameter of "
                                             r"the model but its new ones \(motion_plan_head\.\*\)") as err:
            ck.load_init_weights(model, path)
        assert needle in str(err.value) and "\n" not in str(err.value)


def test_stage2_without_init_from_refuses_to_start_unless_none(infos, tmp_path):
    wd = str(tmp_path / "w")
    with pytest.raises(InputError, match=r"^model\.init_from: expected the stage-1 checkpoint .* found none set; "
                                         r"--set model\.init_from=WORK_DIR \(or =none"):
        train(_stage2(infos, "train.iterations=1"), wd, device="cpu", progress=False)
    assert not os.path.exists(wd)
    with pytest.raises(InputError, match=r"model\.init_from .*nowhere: expected an existing checkpoint file"):
        train(_stage2(infos, f"model.init_from={tmp_path / 'nowhere'}"), wd, device="cpu", progress=False)
    with torch_threads(1):
        train(_stage2(infos, "model.init_from=none", "train.iterations=1"), wd, device="cpu", progress=False,
              overwrite=True)
    assert torch.load(ck.WorkDir(wd).latest(), weights_only=True)["init_from"] is None
    assert not read_jsonl(os.path.join(wd, "log.jsonl"), "init_from")


def test_resume_is_exact_and_does_not_apply_init_from_again(infos, small_stage1, stage2, tmp_path):
    """Resume the stage-2 run from its first checkpoint with init_from pointing nowhere: it is not read, the
    final weights are bit-identical to the uninterrupted run's, and the sha256 travels on."""
    sha = sha256_file(ck.WorkDir(small_stage1).latest())
    cut = str(tmp_path / "cut")
    os.makedirs(cut)
    shutil.copy(ck.WorkDir(stage2).checkpoint(1), cut)
    ck.WorkDir(cut).mark_latest(ck.WorkDir(cut).checkpoint(1), 1)
    with torch_threads(1):
        train(_stage2(infos, f"model.init_from={tmp_path / 'gone'}", "train.iterations=2"), cut, device="cpu",
              progress=False, resume=True)
    a = torch.load(ck.WorkDir(stage2).latest(), weights_only=True)
    b = torch.load(ck.WorkDir(cut).latest(), weights_only=True)
    assert a["iteration"] == b["iteration"] == 2
    assert a["init_from"]["sha256"] == b["init_from"]["sha256"] == sha
    tensors = [k for k in a["model"] if isinstance(a["model"][k], torch.Tensor)]
    assert len(tensors) > 200 and all(torch.equal(a["model"][k], b["model"][k]) for k in tensors)
    queue = "motion_plan_head.instance_queue._extra_state"
    assert torch.equal(a["model"][queue]["anchor_queue"][-1], b["model"][queue]["anchor_queue"][-1])


def test_ddeval_test_one_pass_motion_rows_and_init_sha(infos, small_stage1, stage2, tmp_path, monkeypatch):
    from ddeval_plugins.motion_planning.model import SparseDrivePlanner

    calls = []
    perceive = SparseDrivePlanner.perceive
    monkeypatch.setattr(SparseDrivePlanner, "perceive", lambda self, batch: calls.append(1) or perceive(self, batch))
    out = str(tmp_path / "val.json")
    with torch_threads(1):
        run_test(_stage2(infos, "model.init_from=none"), out, checkpoint=stage2, device="cpu", progress=False)
    with open(out) as f:
        pred = json.load(f)
    assert len(calls) == pred["meta"]["num_samples"] == 10  # one perception pass per frame
    assert pred["meta"]["tasks"] == ["planning", "detection", "map", "motion"]
    assert pred["meta"]["init_from"]["sha256"] == sha256_file(ck.WorkDir(small_stage1).latest())
    for r in pred["results"].values():
        traj, prob = np.asarray(r["motion"]["trajectories"]), np.asarray(r["motion"]["probabilities"])
        assert traj.shape == (len(r["detection"]), 6, 12, 2) and prob.shape == traj.shape[:2]
        assert len(r["plan"]) == 6 and len(r["candidates"]) == 6


class _NoisyPlanner(DrivingModel):
    """A stochastic planner: each plan is drawn from the global torch RNG."""

    inputs = InputSpec(camera=False, ego_status=True)

    def plan(self, batch):
        return PlanOutput(torch.randn(len(batch["token"]), 6, 2, dtype=torch.float64))


def test_test_rng_is_seeded_per_scene_for_any_process_count(infos):
    from ddeval.experiment import DataConfig

    source = build_source(DataConfig(infos_dir=infos, loader="infos", batch_size=4), "both", train=False)
    model = _NoisyPlanner().eval()

    def run(world):
        out = {}
        for rank in range(world):
            batches = scene_batches(source, 4, rank, world)
            out.update(predict(model, source, batches, DistContext(rank, world), progress=False, seed=3))
        return out

    one, two = run(1), run(2)
    assert len(one) == 20 and all(np.array_equal(one[t]["plan"], two[t]["plan"]) for t in one)
    first = str(source.infos[0]["scene_token"])
    torch.manual_seed(scene_seed(3, first))
    expected = torch.randn(4, 6, 2, dtype=torch.float64)[0].float().double().numpy()  # written as float32 values
    assert np.array_equal(one[str(source.tokens[0])]["plan"], expected)
    assert scene_seed(3, first) != scene_seed(4, first)
