"""Checkpoints: atomic writes, weights_only loading, strict loading with one clear error, RNG round trip."""
from __future__ import annotations

import os
import random

import numpy as np
import pytest
import torch
from torch import nn

from ddeval.engine import checkpoint as ck
from ddeval.errors import InputError


class _Net(nn.Module):
    def __init__(self, hidden: int = 4):
        super().__init__()
        self.fc1 = nn.Linear(3, hidden)
        self.fc2 = nn.Linear(hidden, 2)


class _Opaque:
    """Not a tensor or plain value: weights_only loading must refuse it."""


def test_atomic_save_keeps_the_old_file_when_writing_fails(tmp_path):
    path = str(tmp_path / "iter_0000001.pt")
    ck.atomic_torch_save({"a": torch.ones(2)}, path)
    with pytest.raises(Exception):
        ck.atomic_torch_save({"a": torch.zeros(2), "bad": lambda: 0}, path)  # lambdas cannot be pickled
    assert torch.equal(torch.load(path, weights_only=True)["a"], torch.ones(2))
    assert sorted(os.listdir(tmp_path)) == ["iter_0000001.pt"]  # no temporary file left


def test_weights_only_refuses_arbitrary_objects(tmp_path):
    path = str(tmp_path / "evil.pt")
    torch.save({"model": _Opaque()}, path)
    with pytest.raises(InputError, match="weights_only=True"):
        ck.load_checkpoint(path)
    with pytest.raises(InputError, match="no file at"):
        ck.load_checkpoint(str(tmp_path / "absent.pt"))


def test_strict_load_lists_missing_unexpected_and_mis_shaped_keys():
    state = _Net(hidden=8).state_dict()
    del state["fc1.bias"]
    state["extra.weight"] = torch.zeros(1)
    with pytest.raises(ck.CheckpointMismatchError) as err:
        ck.load_model_strict(_Net(hidden=4), state, "checkpoint x.pt")
    msg = str(err.value)
    assert "checkpoint x.pt" in msg
    assert "missing in checkpoint (1): fc1.bias" in msg
    assert "unexpected in checkpoint (1): extra.weight" in msg
    assert "mis-shaped (2): fc1.weight checkpoint [8, 3] vs model [4, 3], fc2.weight checkpoint [2, 8] vs model " \
           "[2, 4]" in msg
    net = _Net(hidden=4)
    good = _Net(hidden=4).state_dict()
    ck.load_model_strict(net, good)
    assert all(torch.equal(net.state_dict()[k], v) for k, v in good.items())


def test_model_state_from_accepts_the_three_layouts(tmp_path):
    sd = _Net().state_dict()
    assert ck.model_state_from({"format": ck.FORMAT, "model": sd}, "p").keys() == sd.keys()
    assert ck.model_state_from({"state_dict": sd, "meta": {}}, "p").keys() == sd.keys()
    assert ck.model_state_from(sd, "p").keys() == sd.keys()
    with pytest.raises(InputError, match="bare state dict"):
        ck.model_state_from({"weights": [1, 2]}, "p")


def test_rng_state_round_trip_survives_weights_only(tmp_path):
    state = ck.capture_rng_state()
    path = str(tmp_path / "rng.pt")
    ck.atomic_torch_save({"rng": [state]}, path)
    first = (random.random(), np.random.rand(), torch.rand(1).item())
    ck.restore_rng_state(ck.load_checkpoint(path)["rng"][0])
    assert (random.random(), np.random.rand(), torch.rand(1).item()) == first


def test_work_dir_latest_and_clear(tmp_path):
    wd = ck.WorkDir(str(tmp_path / "w"))
    assert wd.latest() is None and wd.is_empty()
    for it in (5, 10):
        ck.atomic_torch_save({"i": it}, wd.checkpoint(it))
    assert wd.latest() == wd.checkpoint(10)  # no latest.json: highest iteration
    wd.mark_latest(wd.checkpoint(5), 5)
    assert wd.latest() == wd.checkpoint(5)
    assert ck.resolve_checkpoint(wd.root) == wd.checkpoint(5)
    open(os.path.join(wd.root, "notes.txt"), "w").close()
    wd.clear()
    assert os.listdir(wd.root) == ["notes.txt"]  # only the run's own files are removed
