"""Both loaders deliver the batch fields of `ddeval.interfaces.BATCH_FIELDS` under the same names, shapes, dtypes and
values (the image-free batches computed from the info records, the camera dataset through its own targets code)."""
from __future__ import annotations

import torch

from ddeval.data.dataset import DatasetConfig
from ddeval.engine.loaders import build_source
from ddeval.experiment import DataConfig
from ddeval.interfaces import BATCH_FIELDS

BOTH = [k for k, v in BATCH_FIELDS.items() if v.endswith("both loaders")]
ONLY_INFOS = [k for k, v in BATCH_FIELDS.items() if v.endswith("loader 'infos'")]


def _batch(infos_dir, loader, indices):
    data = DataConfig(infos_dir=infos_dir, loader=loader, dataset=DatasetConfig(with_images=False))
    source = build_source(data, "val", train=False)
    return source.collate([source.dataset[i] for i in indices])


def test_both_loaders_give_the_shared_fields_alike(infos):
    assert set(BOTH) == {"token", "index", "new_sequence", "ego_status", "command", "ego_fut_cmd", "ego_fut_trajs",
                         "ego_fut_masks"}
    indices = [0, 4, 9]  # the scene's first sample (a new sequence), one inside, the last (future cut short)
    a, b = _batch(infos, "infos", indices), _batch(infos, "images", indices)
    assert set(a) <= set(BATCH_FIELDS) and set(BOTH) <= set(b)
    assert a["token"] == b["token"]
    for key in (k for k in BOTH if k != "token"):
        assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, key
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=1e-6, msg=key)
    assert a["new_sequence"].tolist() == [True, False, False] and a["index"].tolist() == indices
    assert a["ego_fut_masks"][2].sum() == 0 and a["ego_fut_masks"][0].sum() == 6  # no future after the last sample
    assert torch.equal(a["ego_fut_cmd"].argmax(1), a["command"])
    assert a["ego_hist_trajs"].shape == (3, 2, 2) and a["ego_hist_masks"][0].sum() == 0  # nothing before the start

    assert set(BOTH) | set(ONLY_INFOS) == set(BATCH_FIELDS)  # every field says which loaders give it
