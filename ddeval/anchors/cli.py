"""``ddeval kmeans``: cluster det / map / motion / plan anchors from an info pickle and write them with a report.

Outputs per kind, in ``--out``: ``kmeans_<kind>_<K>.npz`` (anchors + metadata JSON), ``.png`` (picture),
``_coverage.json`` (coverage report, also printed), and with ``--npy`` SparseDrive's ``kmeans_<kind>_<K>.npy``.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import List

from ddeval.anchors.build import AnchorSet, build_anchors
from ddeval.argtypes import check_output_folder, non_negative_int, positive_float, positive_int
from ddeval.anchors.extract import RANGE_M, extract
from ddeval.data.info_file import load_infos
from ddeval.anchors.io import DEFAULT_K, KINDS, anchor_stem, save_anchors, save_npy
from ddeval.fileio import sha256_file
from ddeval.anchors.report import coverage, format_coverage, plot_anchors, write_coverage
from ddeval.errors import InputError, OutputExistsError

HELP = "cluster det/map/motion/plan anchors from an info pickle (trusted files only: pickles can run code)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``kmeans`` options to ``parser``."""
    parser.add_argument("--infos", required=True,
                        help="info pickle, e.g. data/infos/nuscenes_infos_train.pkl (SparseDrive schema). "
                             "Pickles can run arbitrary code: only pass files from a trusted source")
    parser.add_argument("--kind", choices=KINDS + ("all",), default="all", help="which anchors to cluster")
    parser.add_argument("--out", required=True, help="output folder for the anchor files")
    parser.add_argument("--k", type=positive_int, default=None,
                        help=f"clusters per group (default per kind: {DEFAULT_K}); only with a single --kind")
    parser.add_argument("--seed", type=non_negative_int, default=0, help="root seed; same seed -> identical anchors")
    parser.add_argument("--n-init", type=positive_int, default=10, help="k-means restarts per group (best kept)")
    parser.add_argument("--max-iter", type=positive_int, default=300, help="Lloyd iterations per restart (cap)")
    parser.add_argument("--breathe", type=non_negative_int, default=5,
                        help="breathing-k-means global moves per restart (0 = off; faster on big det sets)")
    parser.add_argument("--range", type=positive_float, default=RANGE_M, dest="range_m",
                        help="motion/det: keep boxes with sqrt(x^2+y^2) < this (m), as SparseDrive")
    parser.add_argument("--npy", action="store_true",
                        help="also write SparseDrive-compatible kmeans_<kind>_<K>.npy files")
    parser.add_argument("--no-plot", action="store_true", help="skip the PNG pictures")
    parser.add_argument("--overwrite", action="store_true", help="replace existing output files")


def run(args: argparse.Namespace) -> int:
    """Run the command; returns 0. Errors are :class:`ddeval.errors.DdevalError` subclasses."""
    kinds = list(KINDS) if args.kind == "all" else [args.kind]
    if args.k is not None and len(kinds) > 1:
        raise InputError("--k", "a single --kind (K differs per kind)", f"--kind {args.kind} --k {args.k}",
                         "run once per kind, e.g. --kind plan --k 6")
    check_output_folder(args.out, "--out")
    out = Path(args.out)
    for kind in kinds:
        _check_outputs(out, kind, _k(args, kind), args)
    infos, _ = load_infos(args.infos)
    sha = sha256_file(args.infos)
    for kind in kinds:
        _run_kind(infos, kind, args, out, sha)
    return 0


def _k(args: argparse.Namespace, kind: str) -> int:
    return DEFAULT_K[kind] if args.k is None else int(args.k)


def _outputs(out: Path, kind: str, k: int, args: argparse.Namespace) -> List[Path]:
    stem = anchor_stem(kind, k)
    paths = [out / f"{stem}.npz", out / f"{stem}_coverage.json"]
    if not args.no_plot:
        paths.append(out / f"{stem}.png")
    if args.npy:
        paths.append(out / f"{stem}.npy")
    return paths


def _check_outputs(out: Path, kind: str, k: int, args: argparse.Namespace) -> None:
    """Fail before any work when an output exists and --overwrite is not given."""
    if args.overwrite:
        return
    for p in _outputs(out, kind, k, args):
        if p.exists():
            raise OutputExistsError(str(p))


def _run_kind(infos: list, kind: str, args: argparse.Namespace, out: Path, sha: str) -> AnchorSet:
    groups = extract(infos, kind, args.range_m)
    k = _k(args, kind)
    print(f"[kmeans] {kind}: {groups.counts()} samples ({groups.stats}); K={k}")
    anchor_set = build_anchors(groups, k, seed=args.seed, n_init=args.n_init, max_iter=args.max_iter,
                               breathe=args.breathe, source=str(Path(args.infos).resolve()),
                               source_sha256=sha, range_m=args.range_m, progress=not args.quiet)
    stem = anchor_stem(kind, k)
    save_anchors(out / f"{stem}.npz", anchor_set.anchors, anchor_set.meta, overwrite=args.overwrite)
    if args.npy:
        save_npy(out / f"{stem}.npy", anchor_set.anchors, overwrite=args.overwrite)
    report = coverage(anchor_set)
    write_coverage(out / f"{stem}_coverage.json", report, overwrite=args.overwrite)
    if not args.no_plot:
        plot_anchors(out / f"{stem}.png", anchor_set, overwrite=args.overwrite)
    print(format_coverage(report))
    print(f"[kmeans] wrote {out / stem}.npz shape {tuple(anchor_set.anchors.shape)}")
    return anchor_set
