"""Declared inputs enforced at test time: the restricted batch, the refusal of undeclared reads (exit 2, no file)
and the honest baselines running unchanged."""
from __future__ import annotations

import os

import numpy as np
import pytest
import torch
from engine_utils import CONST_VEL, GT_ORACLE

from ddeval.cli import main
from ddeval.config import load_config
from ddeval.engine.inputs import (ALWAYS_ALLOWED, FLAG_FIELDS, TRAINING_TARGETS, UndeclaredInputError, allowed,
                                  restricted_batch)
from ddeval.engine.test import run_test
from ddeval.interfaces import DrivingModel, InputSpec

CHEATERS = '''
import torch
from dataclasses import dataclass
from ddeval.experiment import DataConfig, Experiment
from ddeval.interfaces import DrivingModel, InputSpec, PlanOutput


class ReadsFuture(DrivingModel):
    """Declares nothing, returns the GT future."""
    inputs = InputSpec()

    def plan(self, batch):
        return PlanOutput(batch["ego_fut_trajs"])


class ReadsStatus(DrivingModel):
    """Declares the command only, reads the CAN-bus speed."""
    inputs = InputSpec(command=True)

    def plan(self, batch):
        speed = batch.get("ego_status")[:, 6]
        t = torch.arange(1, 7, dtype=speed.dtype) * 0.5
        return PlanOutput(torch.stack([torch.zeros(len(speed), 6), speed[:, None] * t], -1))


@dataclass(frozen=True)
class Cfg:
    kind: str = "future"

    def build(self):
        return ReadsFuture() if self.kind == "future" else ReadsStatus()


config = Experiment(name="cheater", model=Cfg(), data=DataConfig(infos_dir="data/infos", loader="infos"))
'''


class _Spy(DrivingModel):
    inputs = InputSpec(ego_status=True)


def _batch() -> dict:
    return {"token": ["a"], "index": torch.tensor([0]), "new_sequence": torch.tensor([True]),
            "ego_status": torch.zeros(1, 10), "command": torch.tensor([2]), "ego_fut_trajs": torch.zeros(1, 6, 2),
            "gt_bboxes_3d": [torch.zeros(0, 9)], "T_global": torch.eye(4)[None]}


def test_restricted_batch_shows_only_declared_and_always_allowed_fields():
    view = restricted_batch(_batch(), _Spy())
    assert sorted(view) == ["T_global", "ego_status", "index", "new_sequence", "token"]
    assert "ego_status" in view and "command" not in view and "gt_bboxes_3d" not in view and len(view) == 5
    assert view.get("plan_noise") is None  # absent from the batch: an ordinary missing key
    with pytest.raises(KeyError):
        view["plan_noise"]
    for name, flag in (("command", "command"), ("ego_fut_trajs", "gt_future")):
        with pytest.raises(UndeclaredInputError, match=rf"_Spy read batch field '{name}'.*InputSpec\({flag}=True"):
            view.get(name)
    with pytest.raises(UndeclaredInputError, match="a training target: no InputSpec flag allows it"):
        view["gt_bboxes_3d"]
    assert dict(restricted_batch(view, _Spy())) == dict(view)  # idempotent


@pytest.mark.parametrize("flag", sorted(FLAG_FIELDS))
def test_each_flag_allows_exactly_its_fields(flag):
    spec = InputSpec(**{flag: True})
    every = set().union(*FLAG_FIELDS.values())
    assert {f for f in every if allowed(f, spec)} == set(FLAG_FIELDS[flag])
    assert all(allowed(f, spec) for f in ALWAYS_ALLOWED)
    assert not any(allowed(f, spec) for f in TRAINING_TARGETS)
    assert all(allowed(f, InputSpec(), targets=True) for f in TRAINING_TARGETS | FLAG_FIELDS[flag])
    assert not allowed("something_else", InputSpec(), targets=True)
    assert allowed("feature_map_3", spec) == (flag == "camera") and not allowed("det_indices", spec)


@pytest.mark.parametrize("kind,field,flag", [("future", "ego_fut_trajs", "gt_future"),
                                             ("status", "ego_status", "ego_status")])
def test_undeclared_read_is_refused_with_exit_2_and_no_file(infos, tmp_path, capsys, kind, field, flag):
    cfg = tmp_path / "cheater.py"
    cfg.write_text(CHEATERS)
    out = str(tmp_path / "p.json")
    code = main(["--quiet", "test", str(cfg), "--data", infos, "--out", out, "--device", "cpu",
                 "--set", f"model.kind={kind!r}"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and not os.path.exists(out) and len(err.splitlines()) == 1
    cls = "ReadsFuture" if kind == "future" else "ReadsStatus"
    assert f"{cls} read batch field '{field}'" in err and f"InputSpec({flag}=True" in err


@pytest.mark.parametrize("cfg", [CONST_VEL, GT_ORACLE])
def test_honest_baselines_run_unchanged(infos, tmp_path, cfg):
    exp = load_config(cfg, [f"data.infos_dir={infos}"])
    summary = run_test(exp, str(tmp_path / "p.json"), device="cpu", progress=False)
    assert summary["samples"] == 10


def test_flags_cover_every_loader_field():
    from ddeval.interfaces import BATCH_FIELDS

    named = ALWAYS_ALLOWED | set().union(*FLAG_FIELDS.values())
    assert set(BATCH_FIELDS) <= named, sorted(set(BATCH_FIELDS) - named)
    assert np.all([f not in TRAINING_TARGETS for f in named])
