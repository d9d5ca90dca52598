"""`configs/tiny_stage2_sparsedrive.py` with the ego status as an input ("w/ ego status", not the reference): the
ego query adds an embedding of this frame's 10-d CAN-bus ego status (`ego_status_embed`, as VAD's and
BEV-Planner's ego-status rows) and the ego anchor's VY is this frame's CAN-bus speed (`ego_anchor_speed="can_bus"`)
instead of SparseDrive's previous-frame prediction. For CPU runs on synthetic data, where the reference planner
cannot learn the ego speed from the images at this scale (docs/stage2.md); its predictions say so in
`meta.inputs.ego_status`. Same stage-1 start.

    nice ddeval train configs/tiny_stage2_sparsedrive_ego.py --work-dir work/s2_ego --threads 1
    ddeval test configs/tiny_stage2_sparsedrive_ego.py --checkpoint work/s2_ego --out work/s2_ego/val.json
"""
import dataclasses
import os

from ddeval.config import load_config

BASE = load_config(os.path.join(os.path.dirname(os.path.abspath(__file__)), "tiny_stage2_sparsedrive.py"))

config = dataclasses.replace(BASE, name="tiny_stage2_sparsedrive_ego",
                             model=dataclasses.replace(BASE.model, ego_anchor_speed="can_bus",
                                                       ego_status_embed=True))
