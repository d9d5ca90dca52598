"""docs/examples/diffusiondrive_one_batch.py (the runnable example of docs/diffusiondrive.md and docs/checkpoints.md)
runs on a tiny config: a freshly built model and a weights file loaded strictly plan one frame made from arrays;
the start noise passed in is the one used, so the plan is reproducible."""
import importlib.util
import os

import numpy as np
import torch

from engine_utils import ROOT, torch_threads

EXAMPLE = os.path.join(ROOT, "docs", "examples", "diffusiondrive_one_batch.py")
TINY = os.path.join(ROOT, "configs", "tiny_stage2_diffusion.py")
SMALL = ["model.embed_dims=32", "model.det_encoder_dims=(16,4,4,8)", "model.num_det_anchors=24",
         "model.num_det_temp_instances=12", "model.det_num_output=24", "model.num_det=12",
         "model.ego_feature_map_scale=(2,6)", "data.input_size=(176,64)"]


def _example():
    spec = importlib.util.spec_from_file_location("diffusiondrive_one_batch", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_example_plans_one_frame_fresh_and_from_a_weights_file(tmp_path, capsys):
    ex = _example()
    args = ["--config", TINY] + [a for s in SMALL for a in ("--set", s)]
    with torch_threads(1):
        fresh = ex.main(args)
        assert "plan (6 waypoints, m)" in capsys.readouterr().out
        assert fresh["plan"].shape == (6, 2) and fresh["candidates"].shape == (6, 6, 2)
        assert any(torch.equal(fresh["plan"], c) for c in fresh["candidates"])
        noise = torch.as_tensor(np.random.default_rng(0).standard_normal((6, 6, 2)))
        assert torch.equal(fresh["noise"], noise.float())  # the noise passed in is the one used
        torch.manual_seed(1)
        model, size = ex.load_model(TINY, overrides=SMALL)
        path = str(tmp_path / "weights.pt")
        torch.save({"format": "ddeval.weights", "format_version": 1, "state_dict": model.state_dict()}, path)
        loaded = ex.main(args + ["--checkpoint", path])
        direct = ex.plan_frame(model, ex.frame_batch(**ex.demo_arrays(size), noise=noise.numpy()))
    assert torch.equal(loaded["candidates"], direct["candidates"]) and torch.equal(loaded["plan"], direct["plan"])
    assert not torch.equal(loaded["candidates"], fresh["candidates"])  # other weights, same noise


def test_the_python_snippet_of_docs_diffusiondrive_runs(monkeypatch):
    """The doc's ```python block, with the tiny config and fresh weights in place of the released checkpoint."""
    text = open(os.path.join(ROOT, "docs", "diffusiondrive.md")).read()
    block = text.split("```python\n", 1)[1].split("```", 1)[0]
    released = '"configs/diffusiondrive_small_stage2.py", "ckpt/diffusiondrive_stage2.pt"'
    assert released in block
    monkeypatch.syspath_prepend(ROOT)  # `docs.examples` imports as a namespace package from the repository root
    scope: dict = {}
    with torch_threads(1):
        torch.manual_seed(0)
        exec(block.replace(released, f"{TINY!r}, None, {SMALL!r}"), scope)
    out = scope["out"]
    assert out["plan"].shape == (6, 2) and out["candidates"].shape == (6, 6, 2) and out["noise"].shape == (6, 6, 2)
