"""Benchmark: ddeval's k-means objective against scikit-learn's KMeans(n_init=10) on the same anchor data.

    python tools/benchmarks/kmeans_vs_sklearn.py --infos data/infos/train.pkl [--kind all] [--seed 0]

For every kind and group (command / class) it clusters the data ddeval's `kmeans` would cluster, with the same K,
and prints both inertias (sum of squared distances, recomputed by one function) and their relative difference.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from ddeval.anchors.extract import extract
from ddeval.data.info_file import load_infos
from ddeval.anchors.kmeans import inertia, kmeans

DEFAULT_K = {"plan": 6, "motion": 6, "det": 900, "map": 100}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--infos", required=True)
    p.add_argument("--kind", default="all", choices=["all", *DEFAULT_K])
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    from sklearn.cluster import KMeans

    infos, _ = load_infos(args.infos)
    kinds = list(DEFAULT_K) if args.kind == "all" else [args.kind]
    print(f"{'kind':<7}{'group':<22}{'n':>7}{'K':>5}{'ddeval':>14}{'sklearn':>14}{'rel. diff':>11}{'s ours/sk':>12}")
    for kind in kinds:
        groups = extract(infos, kind)
        k = DEFAULT_K[kind]
        for name, data in zip(groups.names, groups.data):
            x = data.reshape(len(data), -1).astype(np.float64)
            if len(x) < k:
                print(f"{kind:<7}{name:<22}{len(x):>7}{k:>5}   too few samples for K")
                continue
            t0 = time.perf_counter()
            ours = kmeans(x, k, seed=args.seed)
            t1 = time.perf_counter()
            sk = KMeans(n_clusters=k, n_init=10, random_state=args.seed).fit(x)
            t2 = time.perf_counter()
            a, b = inertia(x, ours.centers), inertia(x, sk.cluster_centers_)
            print(f"{kind:<7}{name:<22}{len(x):>7}{k:>5}{a:>14.4f}{b:>14.4f}{(a - b) / b:>+11.2e}"
                  f"{t1 - t0:>6.1f}/{t2 - t1:<5.1f}")


if __name__ == "__main__":
    main()
