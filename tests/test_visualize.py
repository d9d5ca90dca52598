"""`ddeval visualize` and `ddeval figures` on the tiny synthetic dataset: drawing never changes a number, every
option on files with and without candidates / detections, bad selections are one-line errors, and the frame
changes behind the pictures (detections into the lidar frame, plans onto CAM_FRONT) give known answers."""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import List, Tuple

import numpy as np
import pytest
from test_score import _cv_plan

from ddeval.cli import main
from ddeval.data.gt_cache import load_gt_cache
from ddeval.eval.predictions import make_meta, write_predictions
from ddeval.eval.score import score
from ddeval.metrics.detection import ground_truth_submission
from ddeval.viz.sample_view import detections_in_lidar

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def cache(infos):
    return load_gt_cache(infos, "val")


@pytest.fixture(scope="module")
def files(cache, tiny_nusc, tmp_path_factory) -> dict:
    """Two predictions files of the val split: plans only, and plans + 6 scored candidates + detections + motion."""
    folder = tmp_path_factory.mktemp("viz_preds")
    det = ground_truth_submission(tiny_nusc, cache.tokens)
    plain, full = {}, {}
    for i, tok in enumerate(cache.tokens):
        s = cache[i]
        plan = _cv_plan(s.ego_fut)
        plain[tok] = {"plan": plan.tolist()}
        shifts = np.linspace(-3.0, 3.0, 6)
        cands = np.stack([s.ego_fut + np.array([dx, 0.0]) * np.linspace(0.2, 1.0, 6)[:, None] for dx in shifts])
        fut = np.repeat(np.zeros((len(det[tok]), 1, 12, 2)), 2, axis=1)
        full[tok] = {"plan": cands[2].tolist(), "candidates": cands.tolist(),
                     "scores": (1.0 - np.abs(shifts) / 3.0).tolist(), "command": int(s.command),
                     "detection": det[tok], "motion": {"trajectories": fut.tolist(),
                                                      "probabilities": np.full((len(det[tok]), 2), 0.5).tolist()}}
    paths = {"plain": str(folder / "plain.json"), "full": str(folder / "full.json")}
    write_predictions(paths["plain"], make_meta("cv_by_hand", camera=False, command=False, command_source="none"),
                      plain)
    write_predictions(paths["full"], make_meta("offsets_of_gt"), full)
    return paths


def _sha(path: str) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _ddeval(argv: List[str], capsys) -> Tuple[int, str, str]:
    """(exit status, stdout, stderr) of one in-process command (argparse errors exit through SystemExit)."""
    try:
        code = main(["--quiet", *argv])
    except SystemExit as exc:
        code = exc.code
    captured = capsys.readouterr()
    return int(code), captured.out, captured.err


def _planning_numbers(doc: dict) -> dict:
    return {name: (r["table"], r["per_step"]) for name, r in doc["planning"].items()}


# -------------------------------------------------------------------------------------- numbers untouched
def test_drawing_never_changes_a_number(files, infos, tiny_root, tmp_path, capsys):
    before = {k: score(p, infos, bootstrap=0) for k, p in files.items()}
    shas = {k: _sha(p) for k, p in files.items()}
    cache_sha = {n: _sha(os.path.join(infos, "gt_cache", n)) for n in ("val.npz", "index.json")}
    for kind, path in files.items():
        code, out, err = _ddeval(["visualize", "--pred", path, "--gt", infos, "--worst", "2", "--by", "collision",
                                  "--dataroot", tiny_root, "--out", str(tmp_path / kind), "--dpi", "40"], capsys)
        assert code == 0, err
    for kind, path in files.items():
        assert _sha(path) == shas[kind]
        after = score(path, infos, bootstrap=0)
        assert _planning_numbers(after) == _planning_numbers(before[kind])
        assert after.get("multimode", {}).get("diversity") == before[kind].get("multimode", {}).get("diversity")
    assert {n: _sha(os.path.join(infos, "gt_cache", n)) for n in cache_sha} == cache_sha


def test_selection_scores_are_the_score_commands(files, infos, tmp_path, capsys):
    """selection.json's per-step L2 and collision flags are the rows of `ddeval score`'s per-sample CSV."""
    import pandas as pd

    sc = tmp_path / "score"
    assert _ddeval(["score", "--pred", files["plain"], "--gt", infos, "--protocol", "stp3", "--out", str(sc),
                    "--bootstrap", "0"], capsys)[0] == 0
    code, _, err = _ddeval(["visualize", "--pred", files["plain"], "--gt", infos, "--worst", "3", "--by", "l2",
                            "--protocol", "stp3", "--out", str(tmp_path / "v"), "--dpi", "30"], capsys)
    assert code == 0, err
    record = json.loads((tmp_path / "v" / "selection.json").read_text())
    table = pd.read_csv(sc / "per_sample_stp3.csv").set_index("token")
    evaluated = table[table["evaluated"]]
    l2_avg = evaluated[[f"L2_{j}" for j in range(1, 7)]].mean(axis=1).sort_values(ascending=False)
    assert [s["token"] for s in record["samples"]] == list(l2_avg.index[:3])
    for s in record["samples"]:
        row = table.loc[s["token"]]
        assert s["L2_per_step_m"] == pytest.approx([row[f"L2_{j}"] for j in range(1, 7)], abs=1e-12)
        assert s["collides_per_step"] == [bool(row[f"obj_box_col_{j}"]) for j in range(1, 7)]
    assert record["protocol"] == "stp3" and record["collision_key"] == "obj_box_col"


# ------------------------------------------------------------------------------------------ every option
@pytest.mark.parametrize("kind", ["plain", "full"])
def test_token_and_best_without_and_with_dataroot(kind, files, infos, tiny_root, cache, tmp_path, capsys):
    token = cache.tokens[4]
    code, out, err = _ddeval(["visualize", "--pred", files[kind], "--gt", infos, "--token", token,
                              "--out", str(tmp_path / "bev"), "--dpi", "30"], capsys)
    assert code == 0, err
    written = out.split()
    assert [os.path.basename(p) for p in written] == [f"01_{token}_bev.png", "selection.json"]
    assert Path(written[0]).read_bytes()[:8] == PNG
    anchors = tmp_path / "plan.npy"  # SparseDrive's bare (3, K, 6, 2) plan-anchor array
    np.save(anchors, np.stack([np.stack([np.c_[np.full(6, dx), np.arange(1, 7.0) * 2] for dx in (-2, 0, 2)])] * 3))
    code, out, err = _ddeval(["visualize", "--pred", files[kind], "--gt", infos, "--token", token, "--anchors",
                              str(anchors), "--out", str(tmp_path / "bev"), "--dpi", "30", "--overwrite"], capsys)
    assert code == 0 and out.split() == written, err
    code, out, err = _ddeval(["visualize", "--pred", files[kind], "--gt", infos, "--best", "1", "--dataroot",
                              tiny_root, "--protocol", "uniad", "--out", str(tmp_path / "cams"), "--dpi", "30"],
                             capsys)
    assert code == 0, err
    names = [os.path.basename(p) for p in out.split()]
    assert [n.split("_", 2)[-1] for n in names[:3]] == ["bev.png", "cam_front.png", "cameras.png"]
    assert all(Path(p).read_bytes()[:8] == PNG for p in out.split()[:3])


@pytest.mark.parametrize("kind,fmt", [("plain", "gif"), ("full", "mp4")])
def test_scene_video(kind, fmt, files, infos, tiny_root, cache, tmp_path, capsys):
    # mp4 through "auto" (imageio-ffmpeg is installed by `make setup`), gif named
    args = ["visualize", "--pred", files[kind], "--gt", infos, "--scene", "scene-0103", "--video",
            "--video-format", "auto" if fmt == "mp4" else fmt, "--no-pictures", "--video-dpi", "30",
            "--out", str(tmp_path / "v")]
    if fmt == "gif":  # stp3 drops the scene's first 2 keyframes before evaluating: drawn as "not evaluated"
        args += ["--protocol", "stp3"]
    if fmt == "mp4":
        args += ["--dataroot", tiny_root, "--anchors", "none-given"]
        code, _, err = _ddeval(args, capsys)
        assert code == 2 and "anchor file" in err  # a bad --anchors path is refused before anything is drawn
        args = args[:-2]
    code, out, err = _ddeval(args, capsys)
    assert code == 0, err
    video = out.split()[-2]
    assert video.endswith(f"scene-0103.{fmt}")
    import imageio.v2 as imageio

    count = len(imageio.mimread(video)) if fmt == "gif" else imageio.get_reader(video, format="FFMPEG").count_frames()
    assert count == sum(1 for t in cache.tokens if cache[t].scene_name == "scene-0103") == 10
    record = json.loads((tmp_path / "v" / "selection.json").read_text())
    assert record["video"] == os.path.basename(video) and len(record["samples"]) == 10


# ------------------------------------------------------------------------------------------ bad selections
@pytest.mark.parametrize("extra,needle", [
    (["--token", "feedbeef"], "--token feedbeef: expected a sample token of the val split"),
    (["--scene", "scene-9999"], "--scene scene-9999: expected a scene of the val split with predictions"),
    (["--worst", "2", "--protocol", "nope"], "--protocol nope: expected one of"),
    (["--worst", "2", "--token", "x"], "expected exactly one of --token, --scene, --worst K, --best K"),
    ([], "expected exactly one of --token, --scene, --worst K, --best K, found none"),
    (["--worst", "2", "--video"], "--video: expected --scene S"),
    (["--worst", "0"], "error: argument --worst"),
])
def test_bad_selection_is_one_line_exit_2(extra, needle, files, infos, tmp_path, capsys):
    code, out, err = _ddeval(["visualize", "--pred", files["plain"], "--gt", infos, "--out",
                              str(tmp_path / "o"), *extra], capsys)
    assert code == 2 and needle in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "o").exists()


def test_nothing_is_overwritten_without_overwrite(files, infos, cache, tmp_path, capsys):
    argv = ["visualize", "--pred", files["plain"], "--gt", infos, "--token", cache.tokens[0], "--out",
            str(tmp_path), "--dpi", "30"]
    assert _ddeval(argv, capsys)[0] == 0
    bev = tmp_path / f"01_{cache.tokens[0]}_bev.png"
    stamp = bev.stat().st_mtime_ns
    code, _, err = _ddeval(argv, capsys)
    assert code == 2 and "already exists; pass --overwrite" in err and bev.stat().st_mtime_ns == stamp
    assert _ddeval(argv + ["--overwrite"], capsys)[0] == 0


def test_dataroot_that_is_not_one_is_refused(files, infos, tmp_path, capsys):
    code, _, err = _ddeval(["visualize", "--pred", files["plain"], "--gt", infos, "--worst", "1", "--dataroot",
                            str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")], capsys)
    assert code == 2 and "--dataroot" in err and "no such folder" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------------------------------ frames
def test_detections_come_back_onto_the_gt_boxes(cache, tiny_nusc):
    """GT annotations written as submission boxes (global frame) and brought back by the planar fit land on the
    cache's lidar-frame boxes."""
    for i in (0, 5, 9):
        s = cache[i]
        det = ground_truth_submission(tiny_nusc, [s.token], min_points=0)[s.token]
        boxes, names, _ = detections_in_lidar(det, s)
        for box, d in zip(boxes, det):
            j = int(np.argmin(np.linalg.norm(s.agent_boxes[:, :2] - box[:2], axis=1)))
            assert np.linalg.norm(s.agent_boxes[j, :2] - box[:2]) < 0.05
            assert np.allclose(s.agent_boxes[j, 3:6], box[3:6], atol=1e-6)
            assert abs(np.angle(np.exp(1j * (s.agent_boxes[j, 6] - box[6])))) < 0.01


def test_ground_ahead_projects_below_the_front_camera_horizon(tiny_nusc, cache):
    from ddeval.viz.cameras import lidar_ground_to_pixels

    token = cache.tokens[3]
    sd = tiny_nusc.get("sample_data", tiny_nusc.get("sample", token)["data"]["CAM_FRONT"])
    near_far = np.array([[0.0, 8.0], [0.0, 30.0], [0.0, -10.0]])  # ahead (lidar +y), and behind
    pix, ok = lidar_ground_to_pixels(tiny_nusc, token, "CAM_FRONT", near_far)
    assert ok.tolist() == [True, True, False]
    assert abs(pix[0, 0] - sd["width"] / 2) < 0.1 * sd["width"]
    assert sd["height"] / 2 < pix[1, 1] < pix[0, 1]  # farther ground is higher in the image, both below centre


def test_mosaic_tiles_are_equal_and_clip_to_their_images(tiny_nusc, cache):
    from ddeval.viz.cameras import mosaic_figure

    fig = mosaic_figure(tiny_nusc, cache.tokens[2], width_in=6.0)
    sizes = {(round(ax.get_position().width, 6), round(ax.get_position().height, 6)) for ax in fig.axes}
    assert len(fig.axes) == 6 and len(sizes) == 1
    for ax in fig.axes:
        h, w = ax.images[0].get_array().shape[:2]
        assert ax.get_xlim() == (0, w) and ax.get_ylim() == (h, 0)
        assert all(line.get_clip_on() for line in ax.lines)
    import matplotlib.pyplot as plt

    plt.close(fig)


# ------------------------------------------------------------------------------------------ figures
def test_figures_modes_diversity_robustness(files, infos, tmp_path, capsys):
    runs = {}
    for name in ("a", "b"):
        runs[name] = tmp_path / name
        assert _ddeval(["score", "--pred", files["full"], "--gt", infos, "--out", str(runs[name]), "--bootstrap",
                        "0"], capsys)[0] == 0
    spec = tmp_path / "sweep.csv"
    spec.write_text("method,noise,metrics\nm1,0.0,a/metrics.json\nm1,0.5,b/metrics.json\n")
    code, out, err = _ddeval(["figures", "--out", str(tmp_path / "fig"), "--pred", files["full"], "--gt", infos,
                              "--metrics", str(runs["a"] / "metrics.json"), "--labels", "mine", "--robustness",
                              str(spec), "--dpi", "40"], capsys)
    assert code == 0, err
    assert sorted(os.path.basename(p) for p in out.split()) == ["diversity.png", "modes.png", "robustness.png"]
    assert all(Path(p).read_bytes()[:8] == PNG for p in out.split())


def test_figures_read_their_numbers_from_metrics(files, infos, tmp_path, capsys):
    from ddeval.viz.figures import diversity_rows, robustness_points

    full = score(files["full"], infos, out_dir=str(tmp_path / "full"), bootstrap=0)
    score(files["plain"], infos, out_dir=str(tmp_path / "plain"), bootstrap=0)
    rows = diversity_rows([str(tmp_path / "full" / "metrics.json")], "sparsedrive", None)
    assert rows[0][1] == pytest.approx(100 * full["multimode"]["diversity"]["D"])
    pts = robustness_points([("m", 1.0, str(tmp_path / "full" / "metrics.json"))], "vad")
    table = full["planning"]["vad"]["table"]
    assert pts["m"] == [(1.0, table["L2"][3], 100 * table["obj_box_col"][3])]
    with pytest.raises(Exception, match="multimode block"):
        diversity_rows([str(tmp_path / "plain" / "metrics.json")], "sparsedrive", None)


@pytest.mark.parametrize("text,needle", [
    ("run,level,file\n", "expected the header method,noise,metrics"),
    ("method,noise,metrics\nm,high,a.json\n", "noise: expected a number, found 'high'"),
    ("method,noise,metrics\n", "expected at least one run row"),
])
def test_bad_robustness_spec_is_one_line(text, needle, tmp_path, capsys):
    spec = tmp_path / "s.csv"
    spec.write_text(text)
    code, _, err = _ddeval(["figures", "--out", str(tmp_path / "f"), "--robustness", str(spec)], capsys)
    assert code == 2 and needle in err and len(err.strip().splitlines()) == 1, err


def test_noise_from_the_metrics_meta(files, infos, tmp_path):
    from ddeval.viz.figures import noise_from_meta

    path = tmp_path / "m.json"
    doc = {"schema": "ddeval.metrics", "meta": {"perception_noise": {"box_xy_std": 0.25}}, "planning": {}}
    path.write_text(json.dumps(doc))
    assert noise_from_meta(str(path), "perception_noise.box_xy_std") == 0.25
    with pytest.raises(Exception, match="no such key"):
        noise_from_meta(str(path), "perception_noise.map_std")
