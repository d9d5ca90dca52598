"""Checks of a nuScenes dataroot before conversion: one clear :class:`InputError` per problem, found in seconds
instead of after minutes of devkit loading.

What ``ddeval create-data`` needs (spec/data.md §5): the version folder with the 13 tables, the map PNGs the ``map``
table names, all four map-expansion JSONs with ``version`` >= 1.3 *as the devkit compares it* (a string
comparison: "1.10" < "1.3"), and the ``can_bus/`` folder. The sample count is compared with the release
(v1.0-mini 404, v1.0-trainval 34149) and a mismatch is a *warning*, not an error: partial downloads are caught by
the devkit itself, and subsets or synthetic datasets in the nuScenes format are legitimate inputs.
"""
from __future__ import annotations

import json
import os
import re
from typing import List, Optional

from ddeval.errors import InputError

#: Versions ``create-data`` converts, with the number of samples of the official release.
VERSIONS = {"v1.0-mini": 404, "v1.0-trainval": 34149}
TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map")
LOCATIONS = ("boston-seaport", "singapore-hollandvillage", "singapore-onenorth", "singapore-queenstown")
#: Fields of each table's records that the devkit and the converter read (the nuScenes schema).
TABLE_FIELDS = {
    "category": ("token", "name", "description"),
    "attribute": ("token", "name", "description"),
    "visibility": ("token", "level", "description"),
    "instance": ("token", "category_token", "nbr_annotations", "first_annotation_token", "last_annotation_token"),
    "sensor": ("token", "channel", "modality"),
    "calibrated_sensor": ("token", "sensor_token", "translation", "rotation", "camera_intrinsic"),
    "ego_pose": ("token", "translation", "rotation", "timestamp"),
    "log": ("token", "logfile", "vehicle", "date_captured", "location"),
    "scene": ("token", "log_token", "nbr_samples", "first_sample_token", "last_sample_token", "name"),
    "sample": ("token", "timestamp", "scene_token", "prev", "next"),
    "sample_data": ("token", "sample_token", "ego_pose_token", "calibrated_sensor_token", "timestamp",
                    "fileformat", "is_key_frame", "filename", "prev", "next"),
    "sample_annotation": ("token", "sample_token", "instance_token", "visibility_token", "attribute_tokens",
                          "translation", "size", "rotation", "prev", "next", "num_lidar_pts", "num_radar_pts"),
    "map": ("token", "log_tokens", "category", "filename"),
}
TABLE_FIX = "re-extract the nuScenes metadata archive (v1.0-*/ holds the 13 JSON tables)"
#: The devkit refuses map expansions whose version string compares below this one.
MIN_MAP_VERSION = "1.3"
_MAP_FIX = ("download 'nuScenes-map-expansion-v1.3' from nuscenes.org and unpack it into <dataroot>/maps/ (it adds "
            "maps/expansion/<location>.json)")


def check_dataroot(dataroot: str, version: str) -> List[str]:
    """Run every check that needs no devkit; raise :class:`InputError` on the first failure.

    Returns:
        Warnings (strings) that do not stop the conversion (currently none before loading; see
        :func:`check_sample_count`).
    """
    if version not in VERSIONS:
        raise InputError("--version", f"one of {sorted(VERSIONS)}", repr(version),
                         "v1.0-test has no annotations, so there is nothing to evaluate against")
    if not os.path.isdir(dataroot):
        found = f"a file at {dataroot}" if os.path.exists(dataroot) else f"no folder at {dataroot}"
        raise InputError("--dataroot", "an existing nuScenes folder", found,
                         "pass the folder that holds v1.0-*/, samples/, sweeps/, maps/ and can_bus/")
    versions_here = sorted(d for d in os.listdir(dataroot)
                           if d.startswith("v1.0-") and os.path.isdir(os.path.join(dataroot, d)))
    if not versions_here and not os.path.isdir(os.path.join(dataroot, "samples")):
        raise InputError(f"--dataroot {dataroot}", "a nuScenes folder (v1.0-*/, samples/, maps/, can_bus/)",
                         f"{_listing(dataroot)}", "pass the folder you unpacked nuScenes into")
    check_tables(dataroot, version, versions_here)
    check_map_expansion(dataroot)
    check_can_bus(dataroot)
    check_map_pngs(dataroot, version)
    return []


def check_tables(dataroot: str, version: str, versions_here: Optional[List[str]] = None) -> None:
    """The version folder exists and holds the 13 tables."""
    folder = os.path.join(dataroot, version)
    if not os.path.isdir(folder):
        found = f"versions {versions_here}" if versions_here else "no v1.0-* folder"
        raise InputError(f"nuScenes tables for {version}", f"a folder {folder}", found,
                         f"unpack the {version} metadata into {dataroot} or pass --version "
                         + (versions_here[0] if versions_here else "matching your download"))
    missing = [t for t in TABLES if not os.path.isfile(os.path.join(folder, f"{t}.json"))]
    if missing:
        raise InputError(f"nuScenes tables in {folder}", f"all 13 tables {list(TABLES)}",
                         f"missing {[m + '.json' for m in missing]}", "re-extract the metadata archive")
    for table in TABLES:
        check_table_ends(os.path.join(folder, f"{table}.json"))


def check_table_ends(path: str) -> None:
    """A table file starts with '[' and ends with ']' (cheap on 400 MB files: catches truncated files and JSON
    objects before minutes of devkit loading; the full parse is the devkit's, see :func:`diagnose_tables`)."""
    size = os.path.getsize(path)
    with open(path, "rb") as f:
        head = f.read(256).lstrip()
        f.seek(max(0, size - 256))
        tail = f.read().rstrip()
    if head[:1] == b"[" and tail[-1:] == b"]":
        return
    if head[:1] == b"{" and tail[-1:] == b"}":
        found = "a JSON object"
    elif not head:
        found = "an empty file"
    elif head[:1] == b"[":
        found = f"a truncated file (a list that ends at byte {size} without its closing ']')"
    else:
        found = f"a file that is not a JSON list (it starts with {head[:12].decode('utf-8', 'replace')!r})"
    raise InputError(f"table {path}", "a JSON list of records", found, TABLE_FIX)


def diagnose_tables(dataroot: str, version: str, exc: BaseException) -> InputError:
    """The error to report when the devkit fails to load the tables with ``exc``: the first table that does not
    parse, is not a list of records or lacks a field (see :func:`check_records`), else ``exc`` itself."""
    from ddeval.fileio import read_json

    folder = os.path.join(dataroot, version)
    for table in TABLES:
        path = os.path.join(folder, f"{table}.json")
        try:
            check_records(table, read_json(path, "table", TABLE_FIX, expect=list), path)
        except InputError as err:
            return err
    return InputError(f"nuScenes tables in {folder}", "tables the nuScenes devkit loads",
                      f"{type(exc).__name__}: {exc}", TABLE_FIX)


def check_records(table: str, records: List, path: str) -> None:
    """Every record of ``table`` is a JSON object with the fields of the nuScenes schema (:data:`TABLE_FIELDS`)."""
    need = TABLE_FIELDS[table]
    for i, rec in enumerate(records):
        if not isinstance(rec, dict):
            raise InputError(f"table {path}, record {i}", "a JSON object", type(rec).__name__, TABLE_FIX)
        missing = [k for k in need if k not in rec]
        if missing:
            raise InputError(f"table {path}, record {i}", f"the fields {list(need)}", f"no {missing}", TABLE_FIX)


def check_map_expansion(dataroot: str) -> None:
    """All four ``maps/expansion/<location>.json`` exist and their version passes the devkit's check."""
    folder = os.path.join(dataroot, "maps", "expansion")
    missing = [loc for loc in LOCATIONS if not os.path.isfile(os.path.join(folder, f"{loc}.json"))]
    if missing:
        raise InputError("nuScenes map expansion", f"{folder}/<location>.json for all of {list(LOCATIONS)}",
                         f"missing {[m + '.json' for m in missing]}", _MAP_FIX)
    for loc in LOCATIONS:
        path = os.path.join(folder, f"{loc}.json")
        found = map_version(path)
        if found is None or found < MIN_MAP_VERSION:  # the devkit's own (string) comparison
            shown = "no 'version' field (the devkit reads it as '1.0')" if found is None else f"version {found!r}"
            hint = (" (compared as text by the devkit, so '1.10' counts as older than '1.3')"
                    if found is not None and _numeric(found) >= _numeric(MIN_MAP_VERSION) else "")
            raise InputError(f"map expansion {path}", f"version >= '{MIN_MAP_VERSION}'", shown + hint, _MAP_FIX)


def map_version(path: str) -> Optional[str]:
    """The ``version`` string of a map-expansion JSON (None if absent). Looks at the file's start first (cheap on
    the real 100 MB files), else parses the whole file."""
    with open(path, "r", errors="replace") as f:
        head = f.read(65536)
    m = re.search(r'"version"\s*:\s*"([^"]*)"', head)
    if m:
        return m.group(1)
    try:
        with open(path, "r") as f:
            data = json.load(f)
    except ValueError as exc:
        raise InputError(f"map expansion {path}", "valid JSON", f"{type(exc).__name__}: {exc}", _MAP_FIX) from None
    version = data.get("version") if isinstance(data, dict) else None
    return None if version is None else str(version)


def check_can_bus(dataroot: str) -> None:
    """``<dataroot>/can_bus/`` exists (the devkit's NuScenesCanBus needs it)."""
    folder = os.path.join(dataroot, "can_bus")
    if not os.path.isdir(folder):
        raise InputError("nuScenes CAN bus expansion", f"a folder {folder}",
                         "a file" if os.path.exists(folder) else "none",
                         "download 'CAN bus expansion' from nuscenes.org and unpack it into the dataroot "
                         "(it creates can_bus/)")


def check_map_pngs(dataroot: str, version: str) -> None:
    """Every map PNG named in ``map.json`` exists (the devkit asserts this at load)."""
    from ddeval.fileio import read_json

    path = os.path.join(dataroot, version, "map.json")
    records = read_json(path, "table", TABLE_FIX, expect=list)
    check_records("map", records, path)
    missing = [r.get("filename", "?") for r in records
               if not os.path.isfile(os.path.join(dataroot, r.get("filename", "")))]
    if missing:
        raise InputError("nuScenes map masks", f"the PNGs named in {path}", f"missing {missing}",
                         "unpack the maps/ folder of the nuScenes download into the dataroot")


def check_sample_count(n_samples: int, version: str) -> List[str]:
    """A warning when the number of samples differs from the official release (subsets are allowed)."""
    expected = VERSIONS[version]
    if n_samples == expected:
        return []
    return [f"{version} has {n_samples} samples here, the official release has {expected}: a partial, custom or "
            f"synthetic dataset (converted anyway)"]


def _numeric(version: str) -> tuple:
    return tuple(int(p) if p.isdigit() else -1 for p in version.split("."))


def _listing(folder: str, limit: int = 8) -> str:
    names = sorted(os.listdir(folder))
    if not names:
        return "an empty folder"
    shown = ", ".join(names[:limit]) + (", …" if len(names) > limit else "")
    return f"entries [{shown}]"
