"""`configs/tiny_stage2_diffusiondrive.py` with the ego status as an input ("w/ ego status", not the reference):
the ego query adds an embedding of this frame's CAN-bus ego status and the ego anchor's VY is the CAN-bus speed,
as in `configs/tiny_stage2_sparsedrive_ego.py` (read from that file). The navigation (plan) queries and the ego
key the diffusion decoder attends to carry it. Predictions say so in `meta.inputs.ego_status`.

    nice ddeval train configs/tiny_stage2_diffusiondrive_ego.py --work-dir work/dd2_ego --threads 1
    ddeval test configs/tiny_stage2_diffusiondrive_ego.py --checkpoint work/dd2_ego --out work/dd2_ego/val.json
"""
import os

from ddeval.config import load_config
from ddeval_plugins.diffusion_planning.configs import from_sparsedrive

BASE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "tiny_stage2_sparsedrive_ego.py")
config = from_sparsedrive(load_config(BASE), "tiny_stage2_diffusiondrive_ego")
