"""`ddeval test`: baselines over infos made by create_data -> predictions files; strict checkpoints; 2 processes;
the one inference call per batch and its checks."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch
from engine_utils import CONST_VEL, EGO_MLP, GT_ORACLE, run_ranks, torch_threads

from ddeval.data.info_file import load_infos
from ddeval.cli import main
from ddeval.config import load_config
from ddeval.fileio import sha256_file
from ddeval.engine.inference import infer_batch
from ddeval.engine.train import train
from ddeval.errors import InputError
from ddeval.eval.predictions import load_predictions
from ddeval.interfaces import Detections, DrivingModel, PlanOutput, Prediction


@pytest.fixture(scope="module")
def mlp_run(infos, tmp_path_factory):
    """A 20-iteration ego MLP run (hidden 32): its work dir."""
    wd = str(tmp_path_factory.mktemp("mlp") / "w")
    exp = load_config(EGO_MLP, [f"data.infos_dir={infos}", "model.hidden=32", "data.batch_size=8",
                                "train.iterations=20", "train.checkpoint_interval=10"])
    with torch_threads(1):
        train(exp, wd, progress=False)
    return wd


def _gt(infos_dir, split="val"):
    recs, _ = load_infos(os.path.join(infos_dir, f"{split}.pkl"))
    return {r["token"]: (np.cumsum(np.asarray(r["gt_ego_fut_trajs"]).reshape(6, 2), 0),
                         np.asarray(r["gt_ego_fut_masks"]).reshape(6)) for r in recs}


def test_gt_oracle_and_constant_velocity_without_checkpoint(infos, tmp_path):
    gt = _gt(infos)
    for cfg in (GT_ORACLE, CONST_VEL):
        out = str(tmp_path / f"{os.path.basename(cfg)}.json")
        assert main(["--quiet", "test", cfg, "--data", infos, "--out", out, "--device", "cpu"]) == 0
        preds = load_predictions(out, expected_tokens=gt.keys())
        meta = preds.meta
        assert meta["checkpoint"] is None and meta["checkpoint_sha256"] is None and meta["split"] == "val"
        assert meta["config"] == os.path.abspath(cfg) and meta["num_samples"] == len(gt) == 10
        assert meta["config_resolved"]["data"]["infos_dir"] == infos
        assert meta["model"] == meta["config_resolved"]["name"]
    oracle = load_predictions(str(tmp_path / "gt_oracle.py.json"))
    assert oracle.meta["inputs"]["gt_future"] is True and oracle.meta["inputs"]["command_source"] == "none"
    for token, (fut, mask) in gt.items():
        valid = mask > 0
        assert np.allclose(oracle.results[token].plan[valid], fut[valid], atol=1e-5)
    cv = load_predictions(str(tmp_path / "constant_velocity.py.json"))
    assert all(np.allclose(r.plan[:, 0], 0.0) for r in cv.results.values())  # straight ahead, lidar x = 0


def test_ego_mlp_needs_a_checkpoint_and_records_it(infos, mlp_run, tmp_path, capsys):
    out = str(tmp_path / "mlp.json")
    overrides = ["--set", "model.hidden=32"]
    assert main(["--quiet", "test", EGO_MLP, "--data", infos, "--out", out, *overrides]) == 2
    assert "pass --checkpoint" in capsys.readouterr().err
    assert main(["--quiet", "test", EGO_MLP, "--data", infos, "--out", out, "--checkpoint", mlp_run,
                 *overrides]) == 0
    meta = load_predictions(out).meta
    ckpt = os.path.join(mlp_run, "iter_0000020.pt")
    assert meta["checkpoint"] == ckpt and meta["checkpoint_sha256"] == sha256_file(ckpt)
    assert meta["checkpoint_iteration"] == 20
    assert meta["inputs"]["command"] is True and meta["inputs"]["command_source"] == "gt_future"
    assert main(["--quiet", "test", EGO_MLP, "--data", infos, "--out", out, "--checkpoint", mlp_run]) == 2
    assert "already exists" in capsys.readouterr().err  # refused before any work
    assert main(["--quiet", "test", EGO_MLP, "--data", infos, "--out", str(tmp_path / "other.json"),
                 "--checkpoint", mlp_run]) == 2  # config hidden 256 vs checkpoint hidden 32
    err = capsys.readouterr().err
    assert "does not match the model" in err and "mis-shaped (9)" in err and "mlp.0.weight checkpoint [32, 17]" in err


def test_two_processes_write_the_same_predictions(infos, mlp_run, tmp_path):
    # split "both" = train + val, 2 scenes: each rank gets one whole scene
    common = ["test", EGO_MLP, "--data", infos, "--split", "both", "--checkpoint", mlp_run, "--set",
              "model.hidden=32", "--set", "data.batch_size=4", "--device", "cpu"]
    one, two = str(tmp_path / "one.json"), str(tmp_path / "two.json")
    with torch_threads(1):
        assert main(["--quiet", *common, "--out", one]) == 0
    run_ranks([*common, "--out", two])
    with open(one) as f1, open(two) as f2:
        a, b = json.load(f1), json.load(f2)
    assert len(a["results"]) == 20 and a["results"] == b["results"]
    assert a["meta"]["world_size"] == 1 and b["meta"]["world_size"] == 2
    assert {k: v for k, v in a["meta"].items() if k != "world_size"} == \
           {k: v for k, v in b["meta"].items() if k != "world_size"}


class _DetectionOnly(DrivingModel):
    """Claims detection and map but fills only detection."""

    tasks = ("detection", "map")

    def infer(self, batch):
        return Prediction(detection=[Detections(torch.zeros(1, 9), torch.ones(1), ["car"]) for _ in batch["token"]])


class _OldStyle(DrivingModel):
    """Returns a bare PlanOutput from forward, as models did before the Prediction contract."""

    def forward(self, batch):
        return PlanOutput(torch.zeros(len(batch["token"]), 6, 2))


def test_one_inference_call_must_fill_every_task():
    batch = {"token": ["a", "b"]}
    assert len(infer_batch(_DetectionOnly().eval(), batch, ("detection",)).detection) == 2
    missing_map = "task 'map' needs its Prediction field for each of the 2 samples, received none"
    with pytest.raises(InputError, match=missing_map):
        infer_batch(_DetectionOnly().eval(), batch, ("detection", "map"))
    with pytest.raises(InputError, match="expected a ddeval.interfaces.Prediction .*found PlanOutput"):
        infer_batch(_OldStyle().eval(), batch, ("planning",))
    with pytest.raises(ValueError, match=r"expected boxes \(2, 9\) and scores \(2,\) for 2 names"):
        Detections(torch.zeros(1, 9), torch.ones(1), ["car", "bus"])
