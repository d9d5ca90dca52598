"""`configs/tiny_stage2_sparsedrive.py` with the ego anchor's speed read from the CAN bus (`ego_anchor_speed=
"can_bus"`): the planner sees this frame's ego speed, as the field's "w/ ego status" planners (AD-MLP, BEV-Planner's
ego-status rows), instead of SparseDrive's previous-frame prediction. Not the reference; for CPU runs on synthetic
data, where the ego speed cannot be learned from the images at this scale (docs/stage2.md). Same stage-1 start.

    nice ddeval train configs/tiny_stage2_sparsedrive_ego.py --work-dir work/s2_ego --threads 1
    ddeval test configs/tiny_stage2_sparsedrive_ego.py --checkpoint work/s2_ego --out work/s2_ego/val.json
"""
import dataclasses
import os

from ddeval.config import load_config

BASE = load_config(os.path.join(os.path.dirname(os.path.abspath(__file__)), "tiny_stage2_sparsedrive.py"))

config = dataclasses.replace(BASE, name="tiny_stage2_sparsedrive_ego",
                             model=dataclasses.replace(BASE.model, ego_anchor_speed="can_bus"))
