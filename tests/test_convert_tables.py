"""`ddeval.data.nuscenes_tables` gives what the nuScenes devkit gives: tables and reverse index, CAN messages, split
lists and the no-CAN blacklist (create-data reads them without importing the devkit)."""
from __future__ import annotations

import subprocess
import sys

import pytest

from ddeval.data.nuscenes_tables import CanBusReader, NuScenesTables, can_blacklist, split_scene_names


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
