"""DiffusionDrive stage 2 at CPU scale (unit tests): `configs/tiny_stage2.py` (ResNet-18, 352 x 128, 64-d, its
motion planner settings, data and schedule, read from that file) with the truncated-diffusion planner in place of
SparseDrive's plan branches: 2 cascade layers and the released schedule (training noise t < 40, inference from
t = 8 with labels [20, 0]). Anchors are generated unless `model.motion_anchors` / `model.plan_anchors` (and the
stage-1 ones) name `ddeval kmeans` files."""
import os

from ddeval.config import load_config
from ddeval_plugins.diffusion_planning.configs import from_sparsedrive

BASE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "tiny_stage2.py")
config = from_sparsedrive(load_config(BASE), "tiny_stage2_diffusion")
