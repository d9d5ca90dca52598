"""The engine on a reduced DiffusionDrive model (`test_two_stage.SMALL + HEAD` on `configs/tiny_stage2_diffusion.py`,
from scratch): exact resume from a mid-run checkpoint, the diffusion noise and timesteps included (they come from
torch's global RNG in training, whose state travels in the checkpoint), with the queue and both instance banks."""
from __future__ import annotations

import os
import shutil
from typing import List

import torch
from engine_utils import torch_threads
from test_two_stage import FROZEN, HEAD, ROOT, SMALL
from test_two_stage_engine import BANKS, QUEUE, TOTAL, _curve, _equal, _load

from ddeval.config import load_config
from ddeval.engine import checkpoint as ck
from ddeval.engine.train import train
from ddeval.engine.train_log import read_jsonl

DIFFUSION = os.path.join(ROOT, "configs", "tiny_stage2_diffusion.py")


def _settings(infos: str) -> List[str]:
    return SMALL + HEAD + FROZEN + [f"data.infos_dir={infos}", f"train.iterations={TOTAL}",
                                    "train.checkpoint_interval=4", "model.init_from=none"]


def test_diffusiondrive_resume_from_a_mid_run_checkpoint_is_bit_identical(infos, tmp_path):
    """A run killed after it logged iteration 6 but before its last checkpoint (the work dir as SIGKILL leaves it:
    checkpoint 4 with the queue full, 4 frames; latest.json on it; the log through iteration 6), resumed: the final
    weights, optimizer state, instance queue and both instance banks, and the logged losses equal the uninterrupted
    run's bit for bit. The one resume test of the camera models: DiffusionDrive's model holds stage 1's detection
    and map heads with their banks, GridMask, dropout and augmentation, SparseDrive's instance queue and ego query,
    and adds the diffusion noise and timesteps. The killed work dir is the uninterrupted run's, cut back: a real
    SIGKILL of `ddeval train` and its resume are test_engine_train's SIGKILL test (the same engine, an ego MLP), a
    kill while a checkpoint is written is test_sigkill_writers'. The resume runs in this process after the
    reference, whose RNG state it must not inherit."""
    ref, cut = str(tmp_path / "ref"), str(tmp_path / "cut")

    def in_process(work_dir: str, resume: bool = False) -> None:
        with torch_threads(1):
            train(load_config(DIFFUSION, _settings(infos)), work_dir, resume=resume, device="cpu", progress=False)

    in_process(ref)
    shutil.copytree(ref, cut)
    work = ck.WorkDir(cut)
    os.unlink(work.checkpoint(TOTAL))
    work.mark_latest(work.checkpoint(4), 4)
    assert [i for i, _ in work.checkpoints()] == [4] and len(_curve(cut)) == TOTAL
    after = [r for r in read_jsonl(work.log) if r.get("iter", 0) > 4]  # what the resume must drop
    assert {r["event"] for r in after} >= {"train", "checkpoint"}  # iterations 5 and 6, checkpoint 6
    saved = _load(cut)
    assert saved["iteration"] == 4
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
    (resumed,) = read_jsonl(os.path.join(cut, "log.jsonl"), "resume")
    assert resumed["iter"] == 4 and resumed["dropped_log_records"] == len(after)
