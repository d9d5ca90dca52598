"""DiffusionDrive (nuScenes, R50) stage 2 (spec/model.md §3): SparseDrive-S's stage 2
(`configs/sparsedrive_small_stage2.py`, read from that file: perception, motion planner, k-means anchors, and the
recipe: batch 48, 5,860 iterations, lr 3e-4, backbone x0.1, perception losses kept, `init_from` the SparseDrive
stage-1 work dir) with the truncated-diffusion planning head in place of SparseDrive's plan branches: 2 cascade
layers shared across denoising steps, training noise t < 40, the GT command's 6 anchors, inference from t = 8 with
timestep labels [20, 0] and the last call's raw regression as output (`model.schedule="reference"`; at test time
`--set model.schedule=ddim --set model.steps=... --set model.t_start=... --set model.n_infer=...` for a genuine
truncated DDIM), top-1 after collision rescoring.

    torchrun --nproc_per_node 8 -m ddeval train configs/diffusiondrive_small_stage2.py --work-dir work/dd_stage2
    torchrun --nproc_per_node 8 -m ddeval test configs/diffusiondrive_small_stage2.py --checkpoint work/dd_stage2 \\
        --out work/dd_stage2/val.json
"""
import os

from ddeval.config import load_config
from ddeval_plugins.diffusion_planning.configs import from_sparsedrive

BASE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "sparsedrive_small_stage2.py")
config = from_sparsedrive(load_config(BASE), "diffusiondrive_small_stage2")
