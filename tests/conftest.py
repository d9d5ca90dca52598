"""Shared fixtures: one tiny synthetic dataset per test session, made by the package itself."""
from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory) -> str:
    """A `tiny` synthetic nuScenes dataroot (2 scenes x 10 keyframes, 800 x 450 images), generated once."""
    from ddeval.synthetic.generate import make_synthetic

    root = str(tmp_path_factory.mktemp("synthetic") / "tiny")
    make_synthetic(root, "tiny", seed=0, image_size=(800, 450), workers=2, progress=False)
    return root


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
