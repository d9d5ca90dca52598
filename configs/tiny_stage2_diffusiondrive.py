"""DiffusionDrive stage 2 at CPU scale on the synthetic mini set, started from `configs/tiny_stage1_mini.py`:
`configs/tiny_stage2_sparsedrive.py` (read from that file: the stage-1 perception, k-means motion / plan anchors,
`init_from="work/s1"`, the 200-iteration recipe) with the truncated-diffusion planning head and the released
schedule (training noise t < 40, inference from t = 8 with labels [20, 0]). Pass stage 1's `--set` values again.

    nice ddeval train configs/tiny_stage2_diffusiondrive.py --work-dir work/dd2 --threads 1
    ddeval test configs/tiny_stage2_diffusiondrive.py --checkpoint work/dd2 --out work/dd2/val.json
    ddeval test configs/tiny_stage2_diffusiondrive.py --checkpoint work/dd2 --out work/dd2/val_ddim.json \\
        --set model.schedule=ddim --set model.steps=3 --set model.n_infer=12
    ddeval score --pred work/dd2/val.json --gt data/infos-mini --protocol all
"""
import os

from ddeval.config import load_config
from ddeval_plugins.diffusion_planning.configs import from_sparsedrive

BASE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "tiny_stage2_sparsedrive.py")
config = from_sparsedrive(load_config(BASE), "tiny_stage2_diffusiondrive")
