"""Anchor files: round trip, metadata, loader expectations, SparseDrive .npy, atomic no-overwrite writes."""
import json

import numpy as np
import pytest

from ddeval.fileio import atomic_write, sha256_file
from ddeval.anchors.io import (
    FORMAT_VERSION,
    REQUIRED_META,
    anchor_stem,
    expected_shape,
    load_anchors,
    save_anchors,
    save_npy,
)
from ddeval.errors import InputError, OutputExistsError


def _meta(shape, kind="plan"):
    meta = {key: None for key in REQUIRED_META}
    meta.update(format_version=FORMAT_VERSION, kind=kind, k=shape[1] if kind == "plan" else shape[0],
                shape=list(shape), frame="lidar", dt=0.5, horizon=6, groups=["right", "left", "straight"],
                source="/data/train.pkl", source_sha256="ab" * 32, seed=0, n_init=10,
                inertia={"right": 1.0}, counts={"right": 10}, ddeval_version="0.1.0")
    return meta


def test_round_trip_with_metadata(tmp_path):
    a = np.random.default_rng(0).normal(size=(3, 6, 6, 2))
    path = save_anchors(tmp_path / "kmeans_plan_6.npz", a, _meta(a.shape))
    with np.load(path, allow_pickle=False) as z:  # no pickle inside
        assert set(z.files) == {"anchors", "meta"}
        assert json.loads(str(z["meta"][()]))["kind"] == "plan"
    af = load_anchors(path, expect_kind="plan", expect_shape=(3, 6, 6, 2))
    assert af.anchors.tobytes() == a.tobytes()
    assert af.meta["source_sha256"] == "ab" * 32 and af.meta["shape"] == [3, 6, 6, 2]


def test_loader_mismatch_says_expected_and_found(tmp_path):
    a = np.zeros((3, 6, 6, 2))
    path = save_anchors(tmp_path / "a.npz", a, _meta(a.shape))
    with pytest.raises(InputError) as e:
        load_anchors(path, expect_kind="motion", expect_shape=(10, 6, 12, 2))
    msg = str(e.value)
    assert "expected kind 'motion', shape (10, 6, 12, 2)" in msg
    assert "found kind 'plan', shape (3, 6, 6, 2)" in msg and "ddeval kmeans" in msg
    with pytest.raises(InputError, match="no file"):
        load_anchors(tmp_path / "missing.npz")


def test_wrong_format_version_and_foreign_npz(tmp_path):
    a = np.zeros((3, 6, 6, 2))
    meta = _meta(a.shape)
    meta["format_version"] = 99
    path = save_anchors(tmp_path / "v99.npz", a, meta)
    with pytest.raises(InputError, match="format_version: expected 1, found 99"):
        load_anchors(path)
    np.savez(tmp_path / "foreign.npz", x=np.zeros(3))
    with pytest.raises(InputError, match="arrays 'anchors' and 'meta'"):
        load_anchors(tmp_path / "foreign.npz")


def test_meta_checked_on_save(tmp_path):
    with pytest.raises(InputError, match="missing"):
        save_anchors(tmp_path / "a.npz", np.zeros((2, 11)), {"kind": "det"})
    with pytest.raises(InputError, match="shape"):
        save_anchors(tmp_path / "a.npz", np.zeros((2, 11)), _meta((3, 11), kind="det"))
    assert not (tmp_path / "a.npz").exists()


def test_no_overwrite_and_atomic_failure(tmp_path):
    a = np.zeros((900, 11))
    path = save_anchors(tmp_path / "d.npz", a, _meta(a.shape, kind="det"))
    with pytest.raises(OutputExistsError, match="--overwrite"):
        save_anchors(path, a, _meta(a.shape, kind="det"))
    save_anchors(path, a + 1, _meta(a.shape, kind="det"), overwrite=True)
    assert load_anchors(path).anchors[0, 0] == 1.0

    def boom(f):
        f.write(b"half")
        raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError):
        atomic_write(tmp_path / "x.bin", boom)
    assert [p.name for p in tmp_path.iterdir()] == ["d.npz"]  # no half file, no temp left


def test_npy_compatibility_shapes_and_names(tmp_path):
    names = {kind: anchor_stem(kind, k) for kind, k in (("plan", 6), ("motion", 6), ("det", 900), ("map", 100))}
    assert names == {"plan": "kmeans_plan_6", "motion": "kmeans_motion_6", "det": "kmeans_det_900",
                     "map": "kmeans_map_100"}
    shapes = {kind: expected_shape(kind) for kind in names}
    assert shapes == {"plan": (3, 6, 6, 2), "motion": (10, 6, 12, 2), "det": (900, 11), "map": (100, 20, 2)}
    p = save_npy(tmp_path / "kmeans_plan_6.npy", np.ones(shapes["plan"]))
    loaded = np.load(p)  # as SparseDrive's config loads it
    assert loaded.shape == (3, 6, 6, 2) and loaded.dtype == np.float64
    af = load_anchors(p, expect_shape=(3, 6, 6, 2))
    assert af.meta == {"format": "npy", "shape": [3, 6, 6, 2]}
    with pytest.raises(InputError, match="shape"):
        load_anchors(p, expect_shape=(6, 6, 2))


def test_sha256(tmp_path):
    p = tmp_path / "f"
    p.write_bytes(b"abc")
    assert sha256_file(p) == "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
