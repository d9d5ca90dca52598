"""Preflight checks of `ddeval create-data`: each broken dataroot gives one clear InputError, before any loading."""
from __future__ import annotations

import json
import os

import pytest

from ddeval.data.convert import create_data
from ddeval.data.preflight import LOCATIONS, check_dataroot, check_sample_count, map_version
from ddeval.errors import InputError


def _mirror(root: str, dst, skip=()) -> str:
    """A dataroot of symlinks to `root`'s entries (maps/expansion files linked one by one), minus `skip`."""
    dst.mkdir()
    for name in os.listdir(root):
        if name in skip or name == "maps":
            continue
        os.symlink(os.path.join(root, name), dst / name)
    if "maps" not in skip:
        (dst / "maps" / "expansion").mkdir(parents=True)
        for name in os.listdir(os.path.join(root, "maps")):
            if name != "expansion":
                os.symlink(os.path.join(root, "maps", name), dst / "maps" / name)
        for loc in LOCATIONS:
            if f"expansion/{loc}" not in skip:
                os.symlink(os.path.join(root, "maps", "expansion", f"{loc}.json"),
                           dst / "maps" / "expansion" / f"{loc}.json")
    return str(dst)


def _error(root: str, version: str = "v1.0-mini") -> str:
    with pytest.raises(InputError) as exc:
        check_dataroot(root, version)
    message = str(exc.value)
    assert "\n" not in message
    return message


def test_good_dataroot_passes(tiny_root):
    assert check_dataroot(tiny_root, "v1.0-mini") == []


def test_missing_dataroot(tmp_path):
    assert "no folder at" in _error(str(tmp_path / "nope"))


def test_not_nuscenes(tmp_path):
    (tmp_path / "photos").mkdir()
    assert "a nuScenes folder" in _error(str(tmp_path))


def test_unknown_version(tiny_root):
    assert "one of ['v1.0-mini', 'v1.0-trainval']" in _error(tiny_root, "v1.0-test")


def test_missing_version_folder(tiny_root, tmp_path):
    root = _mirror(tiny_root, tmp_path / "d")
    message = _error(root, "v1.0-trainval")
    assert "v1.0-trainval" in message and "versions ['v1.0-mini']" in message and "--version v1.0-mini" in message


def test_missing_table(tiny_root, tmp_path):
    root = _mirror(tiny_root, tmp_path / "d", skip=("v1.0-mini",))
    os.mkdir(os.path.join(root, "v1.0-mini"))
    for name in os.listdir(os.path.join(tiny_root, "v1.0-mini")):
        if name != "ego_pose.json":
            os.symlink(os.path.join(tiny_root, "v1.0-mini", name), os.path.join(root, "v1.0-mini", name))
    assert "missing ['ego_pose.json']" in _error(root)


def test_missing_map_file(tiny_root, tmp_path):
    root = _mirror(tiny_root, tmp_path / "d", skip=("expansion/singapore-queenstown",))
    message = _error(root)
    assert "missing ['singapore-queenstown.json']" in message and "map-expansion-v1.3" in message


@pytest.mark.parametrize("version, hint", [("1.2", "version '1.2'"), ("1.10", "compared as text"),
                                           (None, "no 'version' field")])
def test_old_map_version(tiny_root, tmp_path, version, hint):
    root = _mirror(tiny_root, tmp_path / "d", skip=("expansion/boston-seaport",))
    with open(os.path.join(tiny_root, "maps", "expansion", "boston-seaport.json")) as f:
        data = json.load(f)
    if version is None:
        data.pop("version")
    else:
        data["version"] = version
    with open(os.path.join(root, "maps", "expansion", "boston-seaport.json"), "w") as f:
        json.dump(data, f)
    message = _error(root)
    assert "boston-seaport.json" in message and "version >= '1.3'" in message and hint in message


def test_map_version_reads_file_start_or_whole_file(tmp_path):
    (tmp_path / "a.json").write_text('{"version": "1.3", "node": []}')
    (tmp_path / "b.json").write_text('{"node": [' + ",".join(['{"token": "n"}'] * 10000) + '], "version": "1.3"}')
    assert map_version(str(tmp_path / "a.json")) == "1.3" and map_version(str(tmp_path / "b.json")) == "1.3"


def test_missing_can_bus(tiny_root, tmp_path):
    root = _mirror(tiny_root, tmp_path / "d", skip=("can_bus",))
    message = _error(root)
    assert "can_bus" in message and "CAN bus expansion" in message


def test_missing_can_bus_stops_create_data_before_output(tiny_root, tmp_path):
    root = _mirror(tiny_root, tmp_path / "d", skip=("can_bus",))
    with pytest.raises(InputError):
        create_data(root, "v1.0-mini", str(tmp_path / "out"), workers=1, progress=False)
    assert not (tmp_path / "out").exists()


def test_sample_count_is_a_warning():
    assert check_sample_count(404, "v1.0-mini") == []
    assert "404" in check_sample_count(20, "v1.0-mini")[0]
    assert "34149" in check_sample_count(34148, "v1.0-trainval")[0]


def test_broken_map_layers_give_one_message(tmp_path):
    from ddeval.data.map_vectors import LocationMap

    (tmp_path / "maps" / "expansion").mkdir(parents=True)
    (tmp_path / "maps" / "expansion" / "boston-seaport.json").write_text('{"version": "1.3", "node": []}')
    with pytest.raises(InputError, match="boston-seaport.json.*KeyError"):
        LocationMap.from_expansion(str(tmp_path), "boston-seaport")
