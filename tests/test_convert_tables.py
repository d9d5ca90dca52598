"""`ddeval.data.nuscenes_tables` gives what the nuScenes devkit gives: tables and reverse index, CAN messages, split
lists, the no-CAN blacklist and the detection class ranges (create-data and `ddeval test` read them without
importing the devkit)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from ddeval.data.nuscenes_tables import (CanBusReader, NuScenesTables, can_blacklist, detection_class_range,
                                         detection_vocabulary, split_scene_names)


def test_tables_and_reverse_index_equal_the_devkits(tiny_root, tiny_nusc):
    ours = NuScenesTables("v1.0-mini", tiny_root)
    for table in ours.table_names:
        theirs = getattr(tiny_nusc, table)
        if table == "map":  # the devkit adds a MapMask object per record; the converter never reads it
            theirs = [{k: v for k, v in r.items() if k != "mask"} for r in theirs]
        assert getattr(ours, table) == theirs, table
        assert [list(r) for r in getattr(ours, table)] == [list(r) for r in theirs], f"{table}: key order"
        assert ours._token2ind[table] == tiny_nusc._token2ind[table], table
    sample = ours.sample[3]
    assert ours.get("sample", sample["token"]) is sample and ours.getind("sample", sample["token"]) == 3


def test_split_lists_and_blacklist_equal_the_devkits(tmp_path):
    from nuscenes.can_bus.can_bus_api import NuScenesCanBus
    from nuscenes.utils import splits

    for name in ("train", "val", "mini_train", "mini_val", "test"):
        assert split_scene_names(name) == tuple(getattr(splits, name)), name
    (tmp_path / "can_bus").mkdir()  # all the devkit's constructor needs
    assert can_blacklist() == frozenset(NuScenesCanBus(dataroot=str(tmp_path)).can_blacklist)


def test_class_ranges_equal_the_devkits(monkeypatch):
    """Read from the config's JSON, and from the devkit itself when that file is not where it was."""
    from nuscenes.eval.common.config import config_factory

    from ddeval.data import nuscenes_tables

    devkit = dict(config_factory("detection_cvpr_2019").class_range)
    assert detection_class_range() == devkit and devkit["car"] == 50 and devkit["traffic_cone"] == 30
    assert detection_class_range() is not detection_class_range()  # a caller's copy
    monkeypatch.setattr(nuscenes_tables, "_devkit_file", lambda *parts: Path("/nonexistent", *parts))
    assert detection_class_range() == devkit


def test_detection_and_attribute_names_equal_the_devkits(monkeypatch):
    from nuscenes.eval.detection.constants import ATTRIBUTE_NAMES, DETECTION_NAMES

    from ddeval.data import nuscenes_tables

    assert detection_vocabulary() == (tuple(DETECTION_NAMES), tuple(ATTRIBUTE_NAMES))
    assert len(DETECTION_NAMES) == 10 and "vehicle.parked" in ATTRIBUTE_NAMES
    detection_vocabulary.cache_clear()
    monkeypatch.setattr(nuscenes_tables, "_devkit_file", lambda *parts: Path("/nonexistent", *parts))
    assert detection_vocabulary() == (tuple(DETECTION_NAMES), tuple(ATTRIBUTE_NAMES))
    detection_vocabulary.cache_clear()


def test_can_messages_equal_the_devkits(tiny_root, tiny_nusc, tmp_path):
    from nuscenes.can_bus.can_bus_api import NuScenesCanBus

    ours, theirs = CanBusReader(tiny_root), NuScenesCanBus(dataroot=tiny_root)
    for scene in tiny_nusc.scene:
        for message in ("pose", "steeranglefeedback", "meta"):
            assert ours.get_messages(scene["name"], message, print_warnings=False) == \
                theirs.get_messages(scene["name"], message, print_warnings=False)
    blacklisted = f"scene-{min(can_blacklist()):04d}"
    for reader in (ours, theirs):  # both refuse a blacklisted scene, whatever files exist
        with pytest.raises(Exception):
            reader.get_messages(blacklisted, "pose", print_warnings=False)
    with pytest.raises(FileNotFoundError):
        ours.get_messages("scene-9999", "pose")


def test_create_data_does_not_import_the_devkit():
    code = ("import sys; import ddeval.data.convert as c; from ddeval.data.nuscenes_tables import split_scene_names, "
            "can_blacklist; split_scene_names('train'); can_blacklist(); "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('nuscenes', 'matplotlib', 'sklearn', "
            "'torch', 'cv2')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_detection_results_do_not_import_the_devkit():
    """`ddeval test` of a detection model filters its boxes by the devkit's class ranges (read from the JSON),
    converts them to submission boxes (`metrics.submission`) and checks their names as it writes them; the devkit
    is imported only to score them."""
    code = ("import sys, tempfile; from ddeval.eval.results import ResultBuilder, perception_results; "
            "from ddeval.eval.predictions import make_meta, write_predictions; "
            "from ddeval.interfaces import Detections, Prediction; import torch; "
            "info = dict(token='t', lidar2ego_translation=[0, 0, 1.8], lidar2ego_rotation=[1, 0, 0, 0], "
            "ego2global_translation=[300, 600, 0], ego2global_rotation=[1, 0, 0, 0]); "
            "b = ResultBuilder(('detection',), [info], False); "
            "det = Detections(torch.tensor([[1.0, 2, 0, 4, 2, 1.5, 0, 3, 0], [0, 70, 0, 4, 2, 1.5, 0, 0, 0]]), "
            "torch.tensor([0.9, 0.8]), ['car', 'car']); "
            "r = perception_results(Prediction(detection=[det]), ['t'], b.infos, b.class_range, False)['t']; "
            "write_predictions(tempfile.mktemp(suffix='.json'), make_meta('m', tasks=['detection']), dict(t=r)); "
            "print(len(r['detection']), r['detection'][0]['translation'], r['detection'][0]['attribute_name'], "
            "sorted(m for m in sys.modules if m.split('.')[0] == 'nuscenes'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "1 [301.0, 602.0, 1.8] vehicle.moving []"  # the box 70 m out is beyond the car's 50 m

