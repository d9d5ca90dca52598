"""Anchor extraction from hand-made info records, group-size errors, anchor shapes and the kmeans command."""
import argparse
import json
import pickle

import numpy as np
import pytest

from ddeval.anchors import cli
from ddeval.anchors.build import build_anchors
from ddeval.anchors.extract import extract, extract_motion, extract_plan, to_agent_frame
from ddeval.data.info_file import load_infos
from ddeval.vocab import DETECTION_CLASSES
from ddeval.anchors.io import load_anchors
from ddeval.anchors.report import coverage, min_ade
from ddeval.errors import InputError, OutputExistsError

CMD = {"right": [1, 0, 0], "left": [0, 1, 0], "straight": [0, 0, 1]}


def make_info(ts, offsets, mask=None, cmd="straight", boxes=None, names=(), agent=None, agent_mask=None,
              map_annos=None, token=None):
    """One SparseDrive-style info record (only the fields the anchor code reads)."""
    boxes = np.zeros((0, 7)) if boxes is None else np.asarray(boxes, dtype=np.float64)
    n = len(boxes)
    return {
        "token": token or f"tok{ts}",
        "timestamp": ts,
        "gt_ego_fut_trajs": np.asarray(offsets, dtype=np.float32),
        "gt_ego_fut_masks": np.ones(6, np.float32) if mask is None else np.asarray(mask, np.float32),
        "gt_ego_fut_cmd": np.asarray(CMD[cmd], np.float32),
        "gt_boxes": boxes,
        "gt_names": np.asarray(names),
        "gt_velocity": np.zeros((n, 2)),
        "gt_agent_fut_trajs": np.zeros((n, 12, 2), np.float32) if agent is None else np.asarray(agent, np.float32),
        "gt_agent_fut_masks": np.ones((n, 12), np.float32) if agent_mask is None else np.asarray(agent_mask,
                                                                                                  np.float32),
        "map_annos": map_annos if map_annos is not None else {1: [], 0: [], 2: []},
    }


def straight(v):
    """Offsets (6, 2) of driving forward at v m per 0.5 s step."""
    return np.tile([0.0, v], (6, 1))


def test_plan_extraction_cumsum_mask_and_commands():
    turn = np.array([[0.5, 1.0]] * 6)
    infos = [
        make_info(30, straight(1.0)),
        make_info(10, turn, cmd="right"),
        make_info(20, straight(2.0), mask=[1, 1, 1, 1, 1, 0]),  # incomplete: dropped
        make_info(40, -turn * [1, -1], cmd="left"),
    ]
    infos = sorted(infos, key=lambda e: e["timestamp"])
    g = extract_plan(infos)
    assert g.names == ("right", "left", "straight")
    assert g.counts() == {"right": 1, "left": 1, "straight": 1}
    assert g.stats["skipped_incomplete_future"] == 1
    t = np.arange(1, 7)[:, None]
    np.testing.assert_allclose(g.data[0][0], t * [0.5, 1.0])
    np.testing.assert_allclose(g.data[1][0], t * [-0.5, 1.0])
    np.testing.assert_allclose(g.data[2][0], t * [0.0, 1.0])


def test_load_infos_sorts_by_timestamp(tmp_path):
    infos = [make_info(t, straight(1.0)) for t in (3, 1, 2)]
    path = tmp_path / "train.pkl"
    path.write_bytes(pickle.dumps({"infos": infos, "metadata": {"version": "v1.0-mini"}}))
    loaded, meta = load_infos(path)
    assert [i["timestamp"] for i in loaded] == [1, 2, 3] and meta == {"version": "v1.0-mini"}


def test_missing_field_and_bad_pickle_errors(tmp_path):
    info = make_info(1, straight(1.0))
    del info["gt_ego_fut_cmd"]
    with pytest.raises(InputError, match=r"missing \['gt_ego_fut_cmd'\]"):
        extract([info], "plan")
    path = tmp_path / "bad.pkl"
    path.write_bytes(pickle.dumps([1, 2]))
    with pytest.raises(InputError, match="'infos' list"):
        load_infos(path)
    bad_shape = make_info(1, np.zeros((5, 2)))
    with pytest.raises(InputError, match=r"shape \(6, 2\)"):
        extract([bad_shape], "plan")


def test_motion_agent_frame_range_class_and_mask_filters():
    # a car heading +y (yaw pi/2) moving forward 1 m per step: in its frame that is +x
    agent = np.tile([0.0, 1.0], (4, 12, 1))
    boxes = [[0, 10, 0, 4, 2, 1.5, np.pi / 2], [0, 60, 0, 4, 2, 1.5, 0.0],  # 2nd is out of range (60 m)
             [5, 5, 0, 1, 1, 1, 0.0], [1, 1, 0, 1, 1, 1, 0.0]]
    names = ["car", "car", "animal", "pedestrian"]
    mask = np.ones((4, 12))
    mask[3, -1] = 0  # pedestrian future incomplete
    info = make_info(1, straight(1.0), boxes=boxes, names=names, agent=agent, agent_mask=mask)
    g = extract_motion([info])
    counts = g.counts()
    assert counts["car"] == 1 and sum(counts.values()) == 1
    assert g.stats == {"infos": 1, "boxes": 4, "other_names": 1, "out_of_range": 1, "incomplete_future": 1}
    np.testing.assert_allclose(g.data[DETECTION_CLASSES.index("car")][0], np.arange(1, 13)[:, None] * [1.0, 0.0],
                               atol=1e-12)


def test_to_agent_frame_rotation():
    pts = np.array([[[1.0, 0.0], [0.0, 1.0]]])
    out = to_agent_frame(pts, np.array([np.pi / 2]))
    np.testing.assert_allclose(out[0], [[0.0, -1.0], [1.0, 0.0]], atol=1e-12)


def test_det_and_map_extraction():
    boxes = [[1, 2, 3, 4, 2, 1, 0], [54.9, 0, 0, 1, 1, 1, 0], [55, 0, 0, 1, 1, 1, 0]]
    lines = {1: [np.array([[0.0, 0.0], [2.0, 0.0]])], 0: [], 2: [np.array([[1.0, 1.0], [1.0, 3.0], [1.0, 5.0]])]}
    info = make_info(1, straight(1.0), boxes=boxes, names=["car", "x", "y"], map_annos=lines)
    det = extract([info], "det")
    np.testing.assert_allclose(det.data[0], [[1, 2, 3], [54.9, 0, 0]])  # 55 m is excluded (strict <)
    mp = extract([info], "map")
    np.testing.assert_allclose(mp.data[0], [[1.0, 0.0], [1.0, 3.0]])


def test_too_few_samples_names_group_count_and_k():
    infos = [make_info(i, straight(0.1 * i)) for i in range(8)] + [make_info(9, straight(1.0), cmd="left")]
    with pytest.raises(InputError) as e:
        build_anchors(extract_plan(infos), 6, n_init=1)
    msg = str(e.value)
    assert "command 'right': 0 samples" in msg and "command 'left': 1 samples" in msg and "K=6" in msg
    assert "straight" not in msg.split("found")[1]


def _plan_infos(n_per_cmd=12):
    rng = np.random.default_rng(0)
    infos, ts = [], 0
    for cmd, lat in (("right", 0.6), ("left", -0.6), ("straight", 0.0)):
        for i in range(n_per_cmd):
            ts += 1
            off = np.tile([lat, 0.5 + 0.25 * (i % 4)], (6, 1)) + rng.normal(scale=0.02, size=(6, 2))
            boxes = rng.uniform(-40, 40, size=(3, 7))
            boxes[:, 2], boxes[:, 6] = 0.0, rng.uniform(-np.pi, np.pi, 3)
            agent = np.tile(rng.normal(size=(3, 1, 2)), (1, 12, 1))
            names = [DETECTION_CLASSES[(i + j) % 10] for j in range(3)]
            lines = {1: [rng.uniform(-15, 15, size=(4, 2))], 0: [], 2: [rng.uniform(-15, 15, size=(3, 2))]}
            infos.append(make_info(ts, off, cmd=cmd, boxes=boxes, names=names, agent=agent, map_annos=lines))
    return infos


def test_build_plan_anchors_shape_meta_and_coverage():
    s = build_anchors(extract_plan(_plan_infos()), 4, n_init=2, source="x.pkl", source_sha256="00")
    assert s.anchors.shape == (3, 4, 6, 2)
    assert s.meta["frame"] == "lidar" and s.meta["dt"] == 0.5 and s.meta["horizon"] == 6
    assert s.meta["counts"] == {"right": 12, "left": 12, "straight": 12}
    # right anchors are to the right (x > 0), left ones to the left
    assert np.all(s.anchors[0, :, -1, 0] > 0) and np.all(s.anchors[1, :, -1, 0] < 0)
    rep = coverage(s)
    for g in rep["groups"].values():
        assert g["n"] == 12 and g["mean_m"] < 0.1 and g["within_1m"] == 1.0 and g["stationary"] == 0.0


def test_min_ade_known_answer():
    trajs = np.zeros((1, 6, 2))
    anchors = np.stack([np.full((6, 2), [3.0, 4.0]), np.full((6, 2), [0.0, 1.0])])
    assert min_ade(trajs, anchors).tolist() == [1.0]


def _args(tmp_path, **kw):
    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    argv = ["--infos", str(tmp_path / "train.pkl"), "--out", str(tmp_path / "anchors"), "--n-init", "1"]
    for key, val in kw.items():
        flag = "--" + key.replace("_", "-")
        argv += [flag] if val is True else [flag, str(val)]
    args = parser.parse_args(argv)
    args.quiet = True  # a global option of `ddeval`
    return args


def test_kmeans_through_the_ddeval_command(tmp_path, capsys):
    from ddeval.cli import main

    (tmp_path / "train.pkl").write_bytes(pickle.dumps({"infos": _plan_infos(), "metadata": {}}))
    argv = ["--quiet", "kmeans", "--infos", str(tmp_path / "train.pkl"), "--out", str(tmp_path / "a"),
            "--kind", "plan", "--k", "4", "--n-init", "1"]
    assert main(argv) == 0
    assert (tmp_path / "a" / "kmeans_plan_4.npz").is_file()
    assert main(argv) == 2  # exists: refused, one line
    assert "--overwrite" in capsys.readouterr().err


@pytest.mark.parametrize("kind,k,shape", [("plan", 4, (3, 4, 6, 2)), ("motion", 2, (10, 2, 12, 2)),
                                          ("det", 20, (20, 11)), ("map", 10, (10, 20, 2))])
def test_cli_writes_npz_npy_png_and_coverage(tmp_path, kind, k, shape):
    (tmp_path / "train.pkl").write_bytes(pickle.dumps({"infos": _plan_infos(), "metadata": {}}))
    assert cli.run(_args(tmp_path, kind=kind, k=k, npy=True)) == 0
    out = tmp_path / "anchors"
    stem = f"kmeans_{kind}_{k}"
    af = load_anchors(out / f"{stem}.npz", expect_kind=kind, expect_shape=shape)
    npy = np.load(out / f"{stem}.npy", allow_pickle=False)
    assert npy.shape == shape and npy.dtype == np.float64 and np.array_equal(npy, af.anchors)
    assert (out / f"{stem}.png").read_bytes()[:4] == b"\x89PNG"
    rep = json.loads((out / f"{stem}_coverage.json").read_text())
    assert rep["kind"] == kind and sum(g["n"] for g in rep["groups"].values()) == sum(af.meta["counts"].values())
    if kind == "det":
        np.testing.assert_array_equal(af.anchors[:, 3:], np.tile([1, 1, 1, 1, 0, 0, 0, 0], (k, 1)))
    if kind == "map":
        np.testing.assert_allclose(af.anchors[:, -1, 1] - af.anchors[:, 0, 1], 8.0)
    # same seed again -> identical anchors; existing outputs are refused without --overwrite
    with pytest.raises(OutputExistsError):
        cli.run(_args(tmp_path, kind=kind, k=k, npy=True))
    cli.run(_args(tmp_path, kind=kind, k=k, npy=True, overwrite=True, no_plot=True))  # the plot is drawn above
    assert np.array_equal(load_anchors(out / f"{stem}.npz").anchors, af.anchors)


def test_cli_rejects_k_with_all(tmp_path):
    with pytest.raises(InputError, match="single --kind"):
        cli.run(_args(tmp_path, kind="all", k=3))
