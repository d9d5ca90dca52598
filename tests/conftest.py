"""Shared fixtures: one tiny synthetic dataset per test session, made by the package itself.

Under pytest-xdist (``make test`` runs two workers) the session fixtures are made once for all workers: the first
worker to need one builds it in the run's shared temporary folder under a file lock, the others wait and reuse it;
each worker runs torch on one thread, so two workers share the two cores without oversubscribing them.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Callable

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

#: The slowest test files, slowest first (seconds of one worker on this 2-core machine, 2026-12-24, measured with
#: other trainings running: the order, not the seconds, is what counts). Run in this order, with `make test`'s
#: --no-loadscope-reorder (which otherwise sorts files by their test count), the two workers never end on one long
#: file while the other idles (the two workers' sums differed by 6 s of 585); the first needs no dataset, so the
#: first worker runs it while the second builds the session's tiny dataset. Every other file follows in
#: collection order.
SLOW_FIRST = ("test_synthetic_seeds", "test_engine_train", "test_synthetic_dataset", "test_sparse_perception_model",
              "test_visualize", "test_feature_cache", "test_two_stage_engine", "test_tools", "test_diffusion_engine",
              "test_convert_checkpoint", "test_two_stage", "test_two_stage_dist", "test_diffusion_features",
              "test_sigkill_writers", "test_architecture_parity", "test_diffusion_model", "test_stage2_checkable",
              "test_synthetic_trainval", "test_engine_test_perception", "test_anchors_pipeline", "test_demo",
              "test_convert", "test_metrics_windowed", "test_cli_errors")


def pytest_collection_modifyitems(config, items) -> None:
    rank = {name: i for i, name in enumerate(SLOW_FIRST)}
    items.sort(key=lambda item: rank.get(Path(str(item.fspath)).stem, len(rank)))  # stable: the rest keep order


def pytest_configure(config) -> None:
    if os.environ.get("PYTEST_XDIST_WORKER"):
        import torch

        torch.set_num_threads(1)
    elif sys.dont_write_bytecode:
        # PYTHONDONTWRITEBYTECODE (set here): every `python -m ddeval` the tests start would compile ddeval and its
        # plugins again (0.3 s of CPU each); compiled once here, they load from __pycache__ (still up to date)
        import compileall

        for package in ("ddeval", "plugins"):
            compileall.compile_dir(os.path.join(ROOT, package), quiet=1, workers=0)


def shared_folder(tmp_path_factory, name: str, make: Callable[[Path], None]) -> Path:
    """A folder ``make(folder)`` filled once per test run (once per worker set under xdist, guarded by a lock)."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        folder = tmp_path_factory.mktemp(name)
        make(folder)
        return folder
    from filelock import FileLock

    folder = tmp_path_factory.getbasetemp().parent / f"shared-{name}"
    with FileLock(str(folder) + ".lock"):
        if not (folder / ".done").exists():
            folder.mkdir(exist_ok=True)
            make(folder)
            (folder / ".done").touch()
    return folder


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory) -> str:
    """A `tiny` synthetic nuScenes dataroot (2 scenes x 10 keyframes, 800 x 450 images), generated once."""
    from ddeval.synthetic.generate import make_synthetic

    def make(folder: Path) -> None:
        make_synthetic(str(folder / "tiny"), "tiny", seed=0, image_size=(800, 450), workers=2, progress=False)

    return str(shared_folder(tmp_path_factory, "synthetic", make) / "tiny")


@pytest.fixture(scope="session")
def tiny_nusc(tiny_root):
    from nuscenes.nuscenes import NuScenes

    return NuScenes(version="v1.0-mini", dataroot=tiny_root, verbose=False)


@pytest.fixture(scope="session")
def infos(tiny_root, tmp_path_factory) -> str:
    """INFOS_DIR of the tiny dataroot for the engine tests (`engine_utils.engine_infos`: train / val / both /
    train_valid pickles), made once. Test modules that need other infos define their own `infos`."""
    from engine_utils import engine_infos

    return engine_infos(tiny_root, tmp_path_factory)


@pytest.fixture(scope="session")
def small_stage1(infos, tmp_path_factory) -> str:
    """A stage-1 work dir after 1 iteration of the reduced tiny model (`test_two_stage.SMALL`), trained once per run
    for test_two_stage and test_feature_cache (each trained the same one before)."""
    from engine_utils import torch_threads
    from test_two_stage import SMALL, STAGE1

    from ddeval.config import load_config
    from ddeval.engine.train import train

    def make(folder: Path) -> None:
        with torch_threads(1):
            train(load_config(STAGE1, SMALL + [f"data.infos_dir={infos}", "train.iterations=1"]), str(folder / "s1"),
                  device="cpu", progress=False)

    return str(shared_folder(tmp_path_factory, "small-stage1", make) / "s1")
