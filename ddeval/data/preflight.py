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
        raise InputError("--dataroot", "an existing nuScenes folder", f"no folder at {dataroot}",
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
        raise InputError("nuScenes CAN bus expansion", f"a folder {folder}", "none",
                         "download 'CAN bus expansion' from nuscenes.org and unpack it into the dataroot "
                         "(it creates can_bus/)")


def check_map_pngs(dataroot: str, version: str) -> None:
    """Every map PNG named in ``map.json`` exists (the devkit asserts this at load)."""
    path = os.path.join(dataroot, version, "map.json")
    try:
        with open(path, "r") as f:
            records = json.load(f)
    except ValueError as exc:
        raise InputError(f"table {path}", "valid JSON", f"{type(exc).__name__}: {exc}", "re-extract it") from None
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
