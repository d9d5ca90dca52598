"""DiffusionDrive stage 2 at CPU scale on the synthetic mini set with a single decoder layer (no cascade):
`configs/tiny_stage2_diffusiondrive.py` (read from that file: the stage-1 perception of `configs/tiny_stage1_mini.py`,
k-means anchors, `init_from="work/s1"`, the 200-iteration recipe of `configs/tiny_stage2_sparsedrive.py`, the
released schedule) with `num_cascade=1`: one cascade layer, so the pooler samples only at the noisy input and there
is one prediction per call (the paper's cascade ablation). Trains jointly or on cached features
(`--set data.loader=features --set data.features_dir=DIR`). Pass stage 1's `--set` values again.

    nice ddeval train configs/tiny_stage2_diffusiondrive_single.py --work-dir work/dd2_single --threads 1
    ddeval test configs/tiny_stage2_diffusiondrive_single.py --checkpoint work/dd2_single \\
        --out work/dd2_single/val.json
"""
import dataclasses
import os

from ddeval.config import load_config

BASE = load_config(os.path.join(os.path.dirname(os.path.abspath(__file__)), "tiny_stage2_diffusiondrive.py"))
config = dataclasses.replace(BASE, name="tiny_stage2_diffusiondrive_single",
                             model=dataclasses.replace(BASE.model, num_cascade=1))
