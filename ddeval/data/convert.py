"""``ddeval create-data``: nuScenes (real or synthetic) -> SparseDrive info pickles + the GT cache for scoring.

Outputs in ``out_dir``::

    train.pkl, val.pkl          {'infos': [info, ...], 'metadata': {'version': <version>}}; info records in
                                SparseDrive's schema (spec/data.md §1, built by :mod:`ddeval.data.infos`), in the
                                order of the devkit's sample table (SparseDrive's dataset re-sorts by timestamp)
    gt_cache/index.json         GT cache index (format, version, splits, checksums, source)
    gt_cache/train.npz, val.npz per-sample ground truth for scoring (:mod:`ddeval.data.gt_cache`), timestamp order

Splits as SparseDrive: v1.0-mini -> mini_train / mini_val, v1.0-trainval -> train / val (``nuscenes.utils.splits``);
a sample goes to train if its scene is in the train list, otherwise to val. Pickles can run code when loaded:
only load info pickles from a trusted source.

Speed: the tables are read once in the parent (:mod:`ddeval.data.nuscenes_tables`: the devkit's records and reverse
index without importing the devkit, whose import alone costs seconds) and shared with the worker processes by
``fork`` (or read once per worker where only ``spawn`` exists), frozen out of the garbage collector; map geometry is
built once per location; scenes are converted in parallel, each with vectorised box / future / CAN-bus work.
Everything is written under a hidden temporary folder next to ``out_dir`` and renamed into place at the end, so a
failed or killed run leaves no partial output; bad inputs (tables, maps, ``--out``) are :class:`InputError` before
the work starts.
"""
from __future__ import annotations

import argparse
import gc
import json
import logging
import multiprocessing
import os
import pickle
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

from ddeval.argtypes import check_output_file, check_output_folder, positive_int
from ddeval.data import gt_cache as gtc
from ddeval.data.infos import SceneResult, build_scene
from ddeval.data.map_vectors import LocationMap
from ddeval.data.nuscenes_tables import CanBusReader, NuScenesTables, gc_paused, split_scene_names
from ddeval.data.origin import dataroot_origin
from ddeval.data.preflight import (
    TABLE_FIX, TABLES, VERSIONS, check_dataroot, check_records, check_sample_count, diagnose_tables,
)
from ddeval.errors import InputError
from ddeval.fileio import staged_folder

log = logging.getLogger(__name__)

SPLITS = ("train", "val")
#: version -> (train scene list, val scene list) names in ``nuscenes.utils.splits``.
SPLIT_LISTS = {"v1.0-mini": ("mini_train", "mini_val"), "v1.0-trainval": ("train", "val")}
PICKLE_PROTOCOL = 4
TRUST_NOTE = ("info pickles can run arbitrary code when loaded: only load pickles from a trusted source (e.g. your "
              "own create-data output); the GT cache is npz/JSON and safe to share")


def output_paths(out_dir: str | Path) -> Dict[str, Path]:
    """The files ``create_data`` writes, by role."""
    out = Path(out_dir)
    return {"train_pkl": out / "train.pkl", "val_pkl": out / "val.pkl",
            "gt_train": out / "gt_cache" / "train.npz", "gt_val": out / "gt_cache" / "val.npz",
            "gt_index": out / "gt_cache" / gtc.INDEX_NAME}


def create_data(dataroot: str, version: str, out_dir: str, workers: int = 2, overwrite: bool = False,
                progress: bool = True) -> Dict[str, Any]:
    """Convert a nuScenes dataroot into info pickles and a GT cache.

    Args:
        dataroot: nuScenes folder (``<version>/``, ``samples/``, ``sweeps/``, ``maps/`` with ``expansion/``,
            ``can_bus/``). Paths in the infos are ``os.path.join(dataroot, filename)`` with ``dataroot`` as given.
        version: "v1.0-mini" or "v1.0-trainval".
        out_dir: output folder (created if needed).
        workers: processes (scenes are converted in parallel); 1 = in this process.
        overwrite: replace existing outputs; otherwise :class:`OutputExistsError` before any work.
        progress: show a tqdm bar over samples.

    Returns:
        Summary dict: dataroot, version, out, scenes / samples per split, seconds, workers, warnings, files.
    """
    t0 = time.time()
    paths = output_paths(out_dir)
    check_outputs(out_dir, paths, overwrite)
    if workers < 1:
        raise InputError("--workers", "a positive integer", str(workers))
    warnings = check_dataroot(dataroot, version)
    nusc = load_devkit(dataroot, version)
    warnings += check_sample_count(len(nusc.sample), version)
    train_scenes = train_scene_tokens(nusc, version)
    locations = sorted({nusc.get("log", s["log_token"])["location"] for s in nusc.scene})
    t_load = time.time() - t0

    try:
        results = _convert_scenes(nusc, dataroot, version, locations, workers, progress)
        t_convert = time.time() - t0 - t_load
        infos, records = _split_results(nusc, results, train_scenes, warnings)
        del nusc, results  # the tables are not needed any more: free them before the writing's own arrays
        summary = {
            "dataroot": dataroot, "version": version, "out": str(Path(out_dir)),
            "scenes": {s: len({i["scene_token"] for _, i in infos[s]}) for s in SPLITS},
            "samples": {s: len(infos[s]) for s in SPLITS},
            "workers": workers, "load_seconds": round(t_load, 2), "convert_seconds": round(t_convert, 2),
            "warnings": warnings,
            "files": {k: str(v) for k, v in paths.items()},
        }
        t_write = time.time()
        with gc_paused():  # packing creates millions of acyclic arrays and lists
            _write_outputs(paths, version, infos, records, summary)
    finally:
        gc.unfreeze()  # the tables become collectable again once dropped (frozen in _convert_scenes)
    summary["write_seconds"] = round(time.time() - t_write, 2)
    summary["seconds"] = round(time.time() - t0, 2)
    return summary


def _split_results(nusc, results: Dict[str, SceneResult], train_scenes: set, warnings: List[str]
                   ) -> Tuple[Dict[str, List[Tuple[int, dict]]], Dict[str, List[dict]]]:
    """Info and GT records per split (train if the scene is in ``train_scenes``, else val); appends the CAN-bus
    warning to ``warnings`` and logs them all."""
    infos: Dict[str, List[Tuple[int, dict]]] = {s: [] for s in SPLITS}
    records: Dict[str, List[dict]] = {s: [] for s in SPLITS}
    no_can = []
    for scene_token, res in results.items():
        split = "train" if scene_token in train_scenes else "val"
        infos[split] += res.infos
        records[split] += res.gt
        if res.warnings:
            no_can.append(nusc.get("scene", scene_token)["name"])
            for w in res.warnings:
                log.debug(w)
    if no_can:
        warnings.append(f"{len(no_can)} scene(s) without usable CAN bus data, ego_status is all zeros there: "
                        f"{sorted(no_can)}")
    for w in warnings:
        log.warning(w)
    return infos, records


def check_outputs(out_dir: str | Path, paths: Dict[str, Path], overwrite: bool) -> None:
    """Before any work: ``out_dir`` is a folder (or can be made one) and every output can be written as a file
    (not a folder, not existing unless ``overwrite``)."""
    check_output_folder(str(out_dir), "--out")
    for p in paths.values():
        check_output_file(str(p), "--out", overwrite)


def load_devkit(dataroot: str, version: str) -> NuScenesTables:
    """The dataroot's tables with the devkit's reverse index (:class:`ddeval.data.nuscenes_tables.NuScenesTables`,
    the devkit's ``NuScenes`` without its plotting / ML imports), checked; a table that does not load or lacks a
    field of the nuScenes schema is one :class:`InputError` naming the file
    (:func:`ddeval.data.preflight.diagnose_tables`).
    """
    try:
        nusc = NuScenesTables(version=version, dataroot=dataroot)
    except (ValueError, KeyError, TypeError, IndexError, AttributeError) as exc:
        raise diagnose_tables(dataroot, version, exc) from exc
    for table in TABLES:
        check_records(table, getattr(nusc, table), os.path.join(dataroot, version, f"{table}.json"))
    if not nusc.sample:
        raise InputError(f"table {os.path.join(dataroot, version, 'sample.json')}", "at least one sample",
                         "an empty list", TABLE_FIX)
    return nusc


def train_scene_tokens(nusc, version: str) -> set:
    """Tokens of the scenes of the train list for ``version`` that exist in ``nusc`` (everything else is val)."""
    train_names = set(split_scene_names(SPLIT_LISTS[version][0]))
    return {s["token"] for s in nusc.scene if s["name"] in train_names}


# ------------------------------------------------------------------------------------------------ parallel work
@dataclass
class _WorkerState:
    """What a worker needs: the tables, the CAN-bus reader and the per-location maps (built lazily)."""

    nusc: Any
    canbus: Any
    dataroot: str
    maps: Dict[str, LocationMap]

    def map_for(self, location: str) -> LocationMap:
        if location not in self.maps:
            self.maps[location] = LocationMap.from_expansion(self.dataroot, location)
        return self.maps[location]


_STATE: Optional[_WorkerState] = None


def _make_state(nusc, dataroot: str) -> _WorkerState:
    return _WorkerState(nusc, CanBusReader(dataroot), dataroot, {})


def _init_worker(dataroot: str, version: str) -> None:
    """Pool initializer: with ``fork`` the parent's state is inherited; with ``spawn`` load it here once."""
    global _STATE
    if _STATE is None:
        _STATE = _make_state(NuScenesTables(version=version, dataroot=dataroot), dataroot)


def _scene_job(scene_token: str) -> Tuple[str, SceneResult]:
    assert _STATE is not None
    try:
        return scene_token, build_scene(_STATE.nusc, scene_token, _STATE.map_for, _STATE.canbus)
    except KeyError as exc:  # the devkit's get() of a token no table holds: the tables do not fit together
        name = _STATE.nusc.get("scene", scene_token)["name"]
        raise InputError(f"scene {name} of {os.path.join(_STATE.dataroot, _STATE.nusc.version)}",
                         "records whose tokens resolve in the other tables", f"a dangling reference {exc}",
                         TABLE_FIX) from exc


def _convert_scenes(nusc, dataroot: str, version: str, locations: Sequence[str], workers: int,
                    progress: bool) -> Dict[str, SceneResult]:
    """Run :func:`build_scene` over every scene; results keyed by scene token."""
    global _STATE
    from tqdm import tqdm

    _STATE = _make_state(nusc, dataroot)
    for loc in locations:  # once, before forking, so workers share it
        _STATE.map_for(loc)
    gc.freeze()  # long-lived tables and maps: keep the collector off them (and off the workers' shared pages)
    scene_tokens = [s["token"] for s in nusc.scene]
    sizes = {s["token"]: s.get("nbr_samples", 0) for s in nusc.scene}
    results: Dict[str, SceneResult] = {}
    bar = tqdm(total=len(nusc.sample), desc="create-data", unit="sample", disable=not progress)
    try:
        if workers == 1 or len(scene_tokens) <= 1:
            for tok in scene_tokens:
                results[tok] = _scene_job(tok)[1]
                bar.update(len(results[tok].infos))
        else:
            methods = multiprocessing.get_all_start_methods()
            ctx = multiprocessing.get_context("fork" if "fork" in methods else "spawn")
            # largest scenes first: better load balance
            order = sorted(scene_tokens, key=lambda t: -sizes[t])
            with ProcessPoolExecutor(max_workers=min(workers, len(scene_tokens)), mp_context=ctx,
                                     initializer=_init_worker, initargs=(dataroot, version)) as pool:
                futures = [pool.submit(_scene_job, tok) for tok in order]
                for fut in as_completed(futures):
                    tok, res = fut.result()
                    results[tok] = res
                    bar.update(len(res.infos))
    finally:
        bar.close()
        _STATE = None
    return results


# ------------------------------------------------------------------------------------------------------ writing
def _write_outputs(paths: Dict[str, Path], version: str, infos: Dict[str, List[Tuple[int, dict]]],
                   records: Dict[str, List[dict]], summary: Dict[str, Any]) -> None:
    """Write every file into a hidden folder next to the output folder, then publish it
    (:func:`ddeval.fileio.staged_folder`: one rename when the output folder is new or empty; otherwise the files
    are moved in with the GT cache index, the cache's completion marker, last). ``infos`` and ``records`` are
    emptied split by split as they are written, so their memory goes as the files grow."""
    out = paths["train_pkl"].parent
    index_rel = paths["gt_index"].relative_to(out)
    with staged_folder(out, "create-data", last=[str(index_rel)]) as stage:
        (stage / "gt_cache").mkdir()
        for split in SPLITS:
            ordered = [info for _, info in sorted(infos.pop(split), key=lambda e: e[0])]  # freed once written
            with open(stage / paths[f"{split}_pkl"].relative_to(out), "wb") as f:
                pickle.dump({"infos": ordered, "metadata": {"version": version}}, f, protocol=PICKLE_PROTOCOL)
        split_meta = {}
        for split in SPLITS:
            recs = sorted(records.pop(split), key=lambda r: r["timestamp"])
            sha = gtc.write_npz(stage / paths[f"gt_{split}"].relative_to(out), gtc.pack_records(recs))
            split_meta[split] = {"file": f"{split}.npz", "samples": len(recs), "sha256": sha,
                                 "scenes": summary["scenes"][split]}
        source = {"dataroot": os.path.abspath(summary["dataroot"]), "version": version,
                  "written_by": _writer(), "splits_rule": "train list of nuscenes.utils.splits, everything else val",
                  **dataroot_origin(summary["dataroot"], version)}  # real or synthetic (seed): compare's data
        (stage / index_rel).write_text(json.dumps(gtc.index_json(split_meta, source), indent=1))


def _writer() -> str:
    from ddeval import __version__

    return f"ddeval {__version__}"


# ---------------------------------------------------------------------------------------------------------- CLI
HELP = "convert nuScenes into SparseDrive info pickles + a GT cache for scoring (pickles: trusted use only)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``create-data`` options to ``parser``."""
    parser.description = (f"{HELP}. Writes OUT/train.pkl, OUT/val.pkl (SparseDrive schema) and OUT/gt_cache/ "
                          f"(npz + JSON). Note: {TRUST_NOTE}.")
    parser.add_argument("--dataroot", required=True,
                        help="nuScenes folder with <version>/, samples/, sweeps/, maps/expansion/ and can_bus/")
    parser.add_argument("--version", required=True, choices=sorted(VERSIONS), help="dataset version to convert")
    parser.add_argument("--out", required=True, help="output folder (train.pkl, val.pkl, gt_cache/)")
    parser.add_argument("--workers", type=positive_int, default=2, help="processes, one scene at a time each")
    parser.add_argument("--overwrite", action="store_true", help="replace existing outputs in --out")


def run(args: argparse.Namespace) -> int:
    """Run the command and print the summary; returns 0."""
    summary = create_data(args.dataroot, args.version, args.out, args.workers, args.overwrite,
                          progress=not getattr(args, "quiet", False))
    print(format_summary(summary))
    return 0


def format_summary(summary: Dict[str, Any]) -> str:
    """Human-readable lines of a :func:`create_data` summary."""
    lines = [f"converted {summary['dataroot']} ({summary['version']}) in {summary['seconds']} s "
             f"with {summary['workers']} worker(s) (load {summary['load_seconds']} s, convert "
             f"{summary['convert_seconds']} s, write {summary['write_seconds']} s)"]
    for split in SPLITS:
        lines.append(f"{split:<6}{summary['samples'][split]:>7} samples, {summary['scenes'][split]} scenes")
    lines += [f"wrote  {p}" for p in summary["files"].values()]
    lines += [f"warning: {w}" for w in summary["warnings"]]
    lines.append(f"note: {TRUST_NOTE}")
    return "\n".join(lines)
