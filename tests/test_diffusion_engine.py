"""The engine on a reduced DiffusionDrive model (`test_two_stage.SMALL + HEAD` on `configs/tiny_stage2_diffusion.py`,
from scratch): exact resume after SIGKILL, the diffusion noise and timesteps included (they come from torch's
global RNG in training, whose state travels in the checkpoint), with the queue and both instance banks."""
from __future__ import annotations

import os
from typing import List

import torch
from engine_utils import kill_mid_run, torch_threads
from test_two_stage import FROZEN, HEAD, ROOT, SMALL
from test_two_stage_engine import BANKS, QUEUE, TOTAL, _curve, _equal, _load, _sets

from ddeval.config import load_config
from ddeval.engine.train import train

DIFFUSION = os.path.join(ROOT, "configs", "tiny_stage2_diffusion.py")


def _settings(infos: str) -> List[str]:
    return SMALL + HEAD + FROZEN + [f"data.infos_dir={infos}", f"train.iterations={TOTAL}",
                                    "train.checkpoint_interval=4", "model.init_from=none"]


def _train(infos: str, wd: str) -> List[str]:
    return ["train", DIFFUSION, "--work-dir", wd, "--device", "cpu", *_sets(_settings(infos))]


def test_diffusiondrive_resume_after_sigkill_is_bit_identical(infos, tmp_path):
    """Killed after the checkpoint of iteration 4 (queue full: 4 frames), resumed: the final weights, optimizer
    state, instance queue and both instance banks, and the logged losses equal the uninterrupted run's bit for bit.
    The one SIGKILL test of the camera models: DiffusionDrive's model holds stage 1's detection and map heads with
    their banks, GridMask, dropout and augmentation, SparseDrive's instance queue and ego query, and adds the
    diffusion noise and timesteps, so it covers what separate stage-1 and stage-2 SIGKILL tests checked until the
    suite had to fit 6 minutes. The resume runs in this process (after the reference, whose RNG state it must not
    inherit), one torch import less; `ddeval train --resume` itself is test_engine_train's SIGKILL test's."""
    ref, cut = str(tmp_path / "ref"), str(tmp_path / "cut")

    def in_process(work_dir: str, resume: bool = False) -> None:
        with torch_threads(1):
            train(load_config(DIFFUSION, _settings(infos)), work_dir, resume=resume, device="cpu", progress=False)

    killed_at = kill_mid_run(_train(infos, cut), cut, at_least=5, beside=lambda: in_process(ref))
    saved = _load(cut)
    assert saved["iteration"] == 4 and 5 <= killed_at < TOTAL
    queue = saved["model"][QUEUE]
    assert len(queue["feature_queue"]) == 4 and queue["feature_queue"][0].shape == (2, 24, 32)
    assert int(queue["ego_period"].min()) == 4
    assert all(saved["model"][k]["cached_feature"] is not None for k in BANKS)
    assert saved["model"][BANKS[0]]["cached_feature"].shape == (2, 12, 32)
    in_process(cut, resume=True)
    a, b = _load(ref), _load(cut)
    assert a["iteration"] == b["iteration"] == TOTAL
    tensors = [k for k in a["model"] if isinstance(a["model"][k], torch.Tensor)]
    assert any(k.startswith("motion_plan_head.diff_layers.") for k in tensors)
    assert len(tensors) > 300 and all(_equal(a["model"][k], b["model"][k]) for k in tensors)
    assert _equal(a["optimizer"], b["optimizer"]) and len(a["optimizer"]["state"]) > 200
    for k in (QUEUE, *BANKS):
        assert _equal(a["model"][k], b["model"][k]), k
    assert a["model"][QUEUE]["ego_period"].tolist() == [[1], [1]]  # iteration 6 started new sequences
    curve = _curve(ref)
    assert _curve(cut) == curve and len(curve) == TOTAL
