"""The vanilla diffusion policy (the paper's roadmap row "Transfuser_DP": no anchors, pure Gaussian start, 20 DDIM
steps, 20 samples) at CPU scale on the synthetic mini set, with DiffusionDrive's decoder and inputs:
`configs/tiny_stage2_diffusiondrive.py` (read from that file: the stage-1 perception of `configs/tiny_stage1_mini.py`,
the motion planner, `init_from="work/s1"`, the 200-iteration recipe of `configs/tiny_stage2_sparsedrive.py`) with
`prior="gaussian"`: training noises 6 copies of the GT future (normalised) at t uniform over all 1000 steps, with
an L1 loss on every copy and no classification loss; inference starts 20 samples from pure noise and runs DDIM
labelled with the actual noise levels 999, 949, ..., 49 (`schedule="ddim"`, `t_start=999`, `steps=20`); top-1 is
the first sample the collision rescoring keeps (no learnt score). The plan anchors only make the navigation
queries, as in DiffusionDrive. DDP: the classification branch has no loss, so `find_unused_parameters=True`.

    nice ddeval train configs/tiny_stage2_vanilla_dp.py --work-dir work/vdp2 --threads 1
    ddeval test configs/tiny_stage2_vanilla_dp.py --checkpoint work/vdp2 --out work/vdp2/val.json
"""
import dataclasses
import os

from ddeval.config import load_config

BASE = load_config(os.path.join(os.path.dirname(os.path.abspath(__file__)), "tiny_stage2_diffusiondrive.py"))
config = dataclasses.replace(
    BASE, name="tiny_stage2_vanilla_dp",
    model=dataclasses.replace(BASE.model, prior="gaussian", t_trunc=1000, schedule="ddim", t_start=999, steps=20,
                              n_infer=20),
    train=dataclasses.replace(BASE.train, find_unused_parameters=True),
)
