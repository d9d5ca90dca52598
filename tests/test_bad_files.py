"""Every reader of a user file (checkpoints, anchors, infos, predictions, metrics, timing, GT cache, feature cache,
configs) turns any bytes into one named error (DdevalError: exit 2), never another exception: random bytes, an
empty file, a few bytes of text, a truncated zip, a pickle of a foreign object, valid JSON of the wrong shape."""
from __future__ import annotations

import io
import json
import os
import pickle
import zipfile
from collections import OrderedDict
from typing import Callable, Dict

import numpy as np
import pytest
import torch

from ddeval.anchors.io import load_anchors
from ddeval.config import load_config
from ddeval.data import feature_cache as fc
from ddeval.data.gt_cache import load_gt_cache
from ddeval.data.info_file import load_infos
from ddeval.engine.checkpoint import load_checkpoint
from ddeval.errors import DdevalError
from ddeval.eval.compare import load_metrics_runs
from ddeval.eval.paired import paired_compare
from ddeval.eval.predictions import load_predictions
from ddeval.eval.timing import load_timing


def _truncated_zip() -> bytes:
    buf = io.BytesIO()
    torch.save({"model": {"w": torch.zeros(100)}}, buf)
    data = buf.getvalue()
    return data[: len(data) // 2]


def _npz_zip_garbage() -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("anchors.npy", b"not an npy")
    return buf.getvalue()


#: content name -> bytes
CONTENTS: Dict[str, bytes] = {
    "random bytes": np.random.default_rng(0).bytes(513),
    "empty": b"",
    "few bytes of text": b"hello",
    "truncated zip": _truncated_zip(),
    "zip of garbage": _npz_zip_garbage(),
    "foreign pickle": pickle.dumps(OrderedDict(a=zipfile.ZipInfo("x"))),
    "json list": b"[1, 2, 3]",
    "json of the wrong shape": json.dumps({"meta": 1, "results": [], "schema": "ddeval.metrics",
                                           "planning": {"x": 1}}).encode(),
    "not utf-8": b"\xff\xfe\x00bad",
}


def _file(tmp_path, name: str, data: bytes) -> str:
    path = os.path.join(str(tmp_path), name)
    with open(path, "wb") as f:
        f.write(data)
    return path


def _gt_cache(tmp_path, data: bytes) -> None:
    root = os.path.join(str(tmp_path), "infos")
    os.makedirs(os.path.join(root, "gt_cache"))
    for name in ("index.json", "val.npz"):
        _file(os.path.join(root, "gt_cache"), name, data)
    load_gt_cache(root, "val")


def _feature_cache(tmp_path, data: bytes) -> None:
    split = os.path.join(str(tmp_path), "feats", "val")
    os.makedirs(split)
    _file(split, fc.MANIFEST, data)
    fc.open_feature_cache(os.path.join(str(tmp_path), "feats"), "val")


def _paired(tmp_path, data: bytes) -> None:
    path = _file(tmp_path, "metrics.json", data)
    paired_compare(path, path)


READERS: Dict[str, Callable] = {
    "checkpoint": lambda tmp, d: load_checkpoint(_file(tmp, "c.pt", d)),
    "anchors npz": lambda tmp, d: load_anchors(_file(tmp, "a.npz", d)),
    "infos pkl": lambda tmp, d: load_infos(_file(tmp, "val.pkl", d)),
    "predictions json": lambda tmp, d: load_predictions(_file(tmp, "p.json", d)),
    "metrics json": lambda tmp, d: load_metrics_runs([_file(tmp, "metrics.json", d)]),
    "metrics json (paired)": _paired,
    "timing json": lambda tmp, d: load_timing(_file(tmp, "t.json", d)),
    "config py": lambda tmp, d: load_config(_file(tmp, "c.py", d)),
    "gt cache": _gt_cache,
    "feature cache manifest": _feature_cache,
}


@pytest.mark.parametrize("content", list(CONTENTS))
@pytest.mark.parametrize("reader", list(READERS))
def test_any_bytes_give_one_named_error(tmp_path, reader, content):
    with pytest.raises(DdevalError) as info:
        READERS[reader](tmp_path, CONTENTS[content])
    assert str(info.value).strip()


def test_checkpoint_of_text_is_exit_2_not_an_internal_error(infos, tmp_path, capsys):
    from ddeval.cli import main
    from engine_utils import EGO_MLP

    bad = _file(tmp_path, "c.pt", b"hello")
    out = str(tmp_path / "p.json")
    assert main(["--quiet", "test", EGO_MLP, "--checkpoint", bad, "--data", infos, "--out", out,
                 "--device", "cpu"]) == 2
    err = capsys.readouterr().err
    assert "internal error" not in err and f"checkpoint {bad}" in err and not os.path.exists(out)
