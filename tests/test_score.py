"""`ddeval score` end to end on the tiny synthetic dataset: GT as prediction for detection / map / motion, a
constant-velocity planner through the CLI (L2 checked against a direct computation), bad inputs exit 2."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest

from ddeval.cli import main
from ddeval.data.convert import create_data
from ddeval.data.gt_cache import load_gt_cache
from ddeval.eval.predictions import make_meta, write_predictions
from ddeval.eval.score import score
from ddeval.metrics.detection import evaluate_detection, ground_truth_submission
from ddeval.vocab import MAP_CLASSES
from ddeval.metrics.motion import CLASS_RANGE, MOTION_NAME_MAPPING


@pytest.fixture(scope="module")
def infos_dir(tiny_root, tmp_path_factory):
    out = str(tmp_path_factory.mktemp("score") / "infos")
    create_data(tiny_root, "v1.0-mini", out, workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def cache(infos_dir):
    return load_gt_cache(infos_dir, "val")


def _cv_plan(ego_fut: np.ndarray) -> np.ndarray:
    """Constant velocity from the first GT step: waypoint t = (t + 1) * ego_fut[0]; (6, 2)."""
    return np.arange(1, 7, dtype=np.float64)[:, None] * ego_fut[0][None, :]


def _gt_results(cache, nusc):
    """GT as prediction: detection = the annotations, map = the raw polylines, motion = the GT futures (6 modes)."""
    from nuscenes.eval.detection.constants import DETECTION_NAMES

    det = ground_truth_submission(nusc, cache.tokens)
    results = {}
    for i, tok in enumerate(cache.tokens):
        s = cache[i]
        # ground_truth_submission keeps annotations (sample order) with a detection name and >= 1 point
        kept = np.array([n in DETECTION_NAMES for n in s.agent_names], dtype=bool) & (
            s.agent_num_lidar_pts + s.agent_num_radar_pts >= 1)
        assert kept.sum() == len(det[tok])
        fut = s.agent_fut[kept]
        annos = s.map_annos()
        results[tok] = {
            "plan": s.ego_fut.tolist(), "detection": det[tok],
            "map": [{"label": MAP_CLASSES[k], "points": line.tolist(), "score": 1.0}
                    for k in (0, 1, 2) for line in annos[k] if len(line) >= 2],
            "motion": {"trajectories": np.repeat(fut[:, None], 6, axis=1).tolist(),
                       "probabilities": np.full((len(fut), 6), 1 / 6).tolist()},
        }
    return results, det


def _epa_of_perfect(cache, cls):
    """Fraction of the in-range GT agents of ``cls`` (with points) that have at least one future step."""
    have, total = 0, 0
    for i in range(len(cache)):
        s = cache[i]
        merged = np.array([MOTION_NAME_MAPPING.get(str(n)) for n in s.agent_names], dtype=object)
        near = np.linalg.norm(s.agent_global_xy - s.ego_global_xy, axis=1) < CLASS_RANGE[cls]
        sel = (merged == cls) & near & (s.agent_num_lidar_pts + s.agent_num_radar_pts != 0)
        total += int(sel.sum())
        have += int((s.agent_fut_mask[sel].sum(1) > 0).sum())
    return have / total


def test_gt_as_prediction_scores_perfectly(infos_dir, cache, tiny_nusc, tmp_path):
    results, det = _gt_results(cache, tiny_nusc)
    pred = str(tmp_path / "pred.json")
    write_predictions(pred, make_meta("gt-oracle", camera=False), results)
    doc = score(pred, infos_dir, ["sparsedrive"], str(tmp_path / "out"))

    assert doc["gt"]["scored_parts"] == {"detection": len(cache), "map": len(cache), "motion": len(cache)}
    # map: every class present in the GT has AP 1 (the GT is simplified by 0.2 m, well inside 0.5 m)
    present = [c for c in MAP_CLASSES if doc["map"]["per_class"][c]["num_gts"] > 0]
    assert present == list(MAP_CLASSES)
    assert doc["map"]["mAP"] == pytest.approx(1.0)
    # motion: zero errors, EPA = the share of GT agents with a future
    for cls in ("car", "pedestrian"):
        r = doc["motion"][cls]
        assert r["num_gts"] > 0
        assert (r["min_ade_err"], r["min_fde_err"], r["miss_rate_err"]) == pytest.approx((0, 0, 0), abs=1e-9)
        assert r["EPA"] == pytest.approx(_epa_of_perfect(cache, cls))
    # detection: what the devkit gives the GT itself (AP 1 for present classes, 0 for absent ones)
    want = evaluate_detection(tiny_nusc, det, sample_tokens=cache.tokens)
    assert doc["detection"]["mAP"] == pytest.approx(want["mAP"]) and doc["detection"]["NDS"] == pytest.approx(
        want["NDS"])
    present = [c for c, ap in want["mean_dist_aps"].items() if ap > 0]
    assert present and all(doc["detection"]["mean_dist_aps"][c] == pytest.approx(1.0) for c in present)
    # planning with the GT plan: L2 0
    assert doc["planning"]["sparsedrive"]["table"]["L2"] == pytest.approx([0, 0, 0, 0], abs=1e-6)

    saved = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert {"detection", "map", "motion", "planning", "meta", "inputs"} <= set(saved)
    assert saved["map"]["protocol"]["name"] == "sparsedrive_map"
    assert saved["motion"]["protocol"]["name"] == "sparsedrive_motion"
    assert saved["detection"]["protocol"]["name"] == "nuscenes_detection"


def _write_cv(cache, path, tokens=None):
    tokens = cache.tokens if tokens is None else tokens
    results = {t: {"plan": _cv_plan(cache[t].ego_fut).tolist()} for t in tokens}
    write_predictions(path, make_meta("constant-velocity", camera=False, command=False, command_source="none"),
                      results)


def test_cli_constant_velocity_end_to_end(infos_dir, cache, tmp_path, capsys):
    pred, out = str(tmp_path / "cv.json"), str(tmp_path / "out")
    _write_cv(cache, pred)
    assert main(["score", "--pred", pred, "--gt", infos_dir, "--protocol", "sparsedrive", "--out", out]) == 0
    text = capsys.readouterr().out
    assert "protocol sparsedrive" in text
    for group in ("command=right", "command=left", "command=straight", "motion=moving", "motion=stationary"):
        assert f"| {group} |" in text
    assert "detection (" not in text and "map (" not in text  # nothing to score there

    doc = json.loads(open(os.path.join(out, "metrics.json")).read())
    # SparseDrive's L2: over samples with all 6 GT steps, mean of the per-sample mean error over the first 2k steps
    full = cache.arrays["ego_fut_mask"].all(1)
    gt = cache.arrays["ego_fut"][full]
    plans = np.stack([_cv_plan(g) for g in gt])
    err = np.linalg.norm(plans - gt, axis=-1)
    want = [err[:, : 2 * k].mean() for k in (1, 2, 3)]
    assert doc["planning"]["sparsedrive"]["table"]["L2"][:3] == pytest.approx(want, rel=1e-5)
    assert doc["planning"]["sparsedrive"]["num_samples"] == int(full.sum())
    breakdown = doc["planning"]["sparsedrive"]["breakdown"]
    assert sum(breakdown[f"command={c}"]["num_samples"] for c in ("right", "left", "straight")) == int(full.sum())
    assert os.path.isfile(os.path.join(out, "per_sample_sparsedrive.csv"))
    assert doc["gt"]["scored_parts"] == {"detection": 0, "map": 0, "motion": 0}
    assert doc["inputs"]["command"] is False


def test_cli_bad_inputs_exit_2_with_one_line(infos_dir, tmp_path, capsys):
    train = load_gt_cache(infos_dir, "train")
    wrong_split = str(tmp_path / "train_tokens.json")
    _write_cv(train, wrong_split)
    assert main(["score", "--pred", wrong_split, "--gt", infos_dir]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "ddeval score: error:" in err

    bad_schema = tmp_path / "schema.json"
    data = json.loads(open(wrong_split).read())
    data["meta"]["schema"] = "something.else"
    bad_schema.write_text(json.dumps(data))
    assert main(["score", "--pred", str(bad_schema), "--gt", infos_dir]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "meta.schema" in err


def test_detection_without_dataroot_is_one_clear_error(infos_dir, cache, tiny_nusc, tmp_path, capsys):
    results = {t: {"plan": cache[t].ego_fut.tolist(), "detection": []} for t in cache.tokens}
    pred = str(tmp_path / "det.json")
    write_predictions(pred, make_meta("empty-det", camera=False), results)
    assert main(["score", "--pred", pred, "--gt", infos_dir, "--protocol", "sparsedrive",
                 "--dataroot", str(tmp_path / "nowhere")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--dataroot" in err


def test_stp3_drops_samples_without_two_earlier_keyframes(infos_dir, cache, tmp_path):
    """ST-P3 needs 3 past/present + 6 future keyframes: the first 2 and last 6 of each scene are not scored."""
    from ddeval.eval.score import past_frames

    path = str(tmp_path / "cv.json")
    _write_cv(cache, path)
    doc = score(path, infos_dir, ["stp3", "sparsedrive"])
    past = past_frames(cache)
    full = cache.arrays["ego_fut_mask"].all(axis=1)
    assert past.tolist()[:3] == [0, 1, 2]
    assert doc["planning"]["sparsedrive"]["num_samples"] == int(full.sum())
    assert doc["planning"]["stp3"]["num_samples"] == int((full & (past >= 2)).sum()) < int(full.sum())


def test_bevplanner_uses_each_samples_calibration_and_its_own_boundaries(infos_dir, cache, tiny_nusc, tmp_path):
    """`bevplanner` 1.2: ddeval score passes the cache's per-sample LIDAR_TOP calibration, BEV-Planner's own
    ego-frame boundaries and the exact future-box headings to evaluate_planning."""
    from ddeval.eval.score import obstacles
    from ddeval.metrics.planning import evaluate_planning

    path = str(tmp_path / "cv.json")
    _write_cv(cache, path)
    got = score(path, infos_dir, ["bevplanner"])["planning"]["bevplanner"]
    assert got["protocol"]["version"] == "1.3"
    a = cache.arrays
    plans = np.stack([_cv_plan(cache[t].ego_fut) for t in cache.tokens]).astype(np.float32)
    want = evaluate_planning(plans, a["ego_fut"].astype(np.float32), a["ego_fut_mask"].astype(np.float32),
                             obstacles(cache, "bevplanner"), protocol="bevplanner", commands=a["command"],
                             lidar2ego=cache.lidar2ego(), boundaries_frame="ego",
                             boundaries=[cache.bevplanner_boundaries(i) for i in range(len(cache))])
    assert json.dumps(got["table"]) == json.dumps(want.to_dict()["table"])
    # the calibration is the sample's LIDAR_TOP calibrated_sensor record (not the nominal 0.985793 m)
    sd = tiny_nusc.get("sample_data", tiny_nusc.get("sample", cache.tokens[0])["data"]["LIDAR_TOP"])
    cs = tiny_nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
    np.testing.assert_array_equal(cache[0].lidar2ego_translation, cs["translation"])
    np.testing.assert_array_equal(cache[0].lidar2ego_rotation, cs["rotation"])
    assert abs(cache.lidar2ego([0])[0, 0, 3] - 0.985793) > 1e-3
    # BEV-Planner's boxes take the exact heading (fut_box_heading); the box-polygon protocol keeps SparseDrive's yaw
    i = int(np.argmax([sum(len(b) for b in s) for s in obstacles(cache, "bevplanner")]))
    t = int(np.argmax([len(b) for b in obstacles(cache, "bevplanner")[i]]))
    heading = obstacles(cache, "bevplanner")[i][t][:, 6]
    assert len(heading) and np.isin(heading, cache[i].fut_box_heading[t]).all()
    assert not np.isin(heading, cache[i].fut_boxes[t][:, 6]).all()


# ------------------------------------------------------------------ obstacle selection from a hand-built GT cache
def _obstacle_record(k: int, name: str, lidar: int, radar: int, visibility: int) -> dict:
    """Keyframe k of a 3-keyframe scene: the ego drives straight ahead (lidar y, 2.5 m per step); one object
    (instance 7) stands 5 m to its right, 8 m long along y and 4 m wide, at the ego's height at every future step,
    both as the current agent (moved along its future) and as each future keyframe's annotation."""
    steps = np.arange(1, 7)
    box = np.array([5.0, 0.0, 0.0, 8.0, 4.0, 1.5, np.pi / 2])
    fut = [np.array([[5.0, 2.5 * s, 0.0, 8.0, 4.0, 1.5, np.pi / 2]]) for s in steps]
    one = [np.array([v]) for v in (name, lidar, radar, 7, np.pi / 2)]
    return {
        "token": f"s{k}", "scene_token": "sc", "scene_name": "scene-0001", "timestamp": 10 ** 6 + 500000 * k,
        "ego_fut": np.stack([np.zeros(6), 2.5 * steps], axis=1), "ego_fut_mask": np.ones(6, bool), "command": 2,
        "ego_global_xy": np.zeros(2), "lidar2ego_translation": np.array([0.985793, 0.0, 1.84]),
        "lidar2ego_rotation": np.array([np.cos(-np.pi / 4), 0.0, 0.0, np.sin(-np.pi / 4)]),
        "fut_boxes": fut, "fut_box_names": [one[0]] * 6, "fut_box_num_lidar_pts": [one[1]] * 6,
        "fut_box_num_radar_pts": [one[2]] * 6, "fut_box_instance": [one[3]] * 6, "fut_box_heading": [one[4]] * 6,
        "agent_boxes": box[None], "agent_names": np.array([name]), "agent_num_lidar_pts": np.array([lidar]),
        "agent_num_radar_pts": np.array([radar]), "agent_instance": np.array([7]),
        "agent_visibility": np.array([visibility]), "agent_global_xy": np.zeros((1, 2)),
        "agent_fut": np.stack([np.full(12, 5.0), 2.5 * np.arange(1, 13)], axis=1)[None],
        "agent_fut_mask": np.ones((1, 12), bool), "agent_fut_yaw": np.full((1, 12), np.pi / 2),
        "ped_crossings": [], "boundaries": [], "dividers": [], "bevplanner_boundaries": [],
        "bevplanner_map_fallback": False,
    }


# (name, lidar points, radar points, visibility bin) -> which protocols count the object as an obstacle
_OBSTACLE_CASES = {
    ("car", 5, 0, 4): {"sparsedrive", "stp3", "vad", "uniad", "bevplanner"},
    ("car", 0, 3, 4): {"stp3", "uniad", "bevplanner"},      # radar only: BEV-Planner's lidar + radar > 0
    ("car", 0, 0, 4): {"stp3", "uniad"},                    # no points: only the references without a point filter
    ("car", 5, 0, 1): {"sparsedrive", "vad", "uniad", "bevplanner"},  # 0-40 % visible: not in ST-P3's instance map
    ("barrier", 5, 0, 4): {"sparsedrive"},
    ("vehicle.emergency.police", 5, 0, 4): {"sparsedrive", "stp3"},
    ("pedestrian", 5, 0, 4): {"sparsedrive", "stp3", "vad"},
    ("human.pedestrian.stroller", 5, 0, 4): {"sparsedrive", "stp3"},
}


@pytest.mark.parametrize("case", sorted(_OBSTACLE_CASES), ids=lambda c: "-".join(map(str, c)))
def test_each_protocol_picks_its_own_obstacles_from_the_cache(tmp_path, case):
    """A plan that swerves 5 m right into the object collides (Col. > 0) exactly under the protocols whose
    reference counts that object; the GT (straight ahead) never does."""
    import json as _json

    from ddeval.data import gt_cache as gtc
    from ddeval.eval.score import obstacles

    records = [_obstacle_record(k, *case) for k in range(3)]
    folder = tmp_path / "gt" / "gt_cache"
    folder.mkdir(parents=True)
    sha = gtc.write_npz(folder / "val.npz", gtc.pack_records(records))
    index = gtc.index_json({"val": {"file": "val.npz", "samples": 3, "sha256": sha}}, {})
    (folder / gtc.INDEX_NAME).write_text(_json.dumps(index))
    pred = str(tmp_path / "swerve.json")
    plan = np.stack([np.full(6, 5.0), 2.5 * np.arange(1, 7)], axis=1)
    write_predictions(pred, make_meta("swerve", camera=False, command=False, command_source="none"),
                      {"s2": {"plan": plan.tolist()}})
    doc = score(pred, str(tmp_path / "gt"), ["all"], allow_missing=True)
    cache = load_gt_cache(tmp_path / "gt")
    for name, result in doc["planning"].items():
        want = name in _OBSTACLE_CASES[case]
        assert result["num_samples"] == 1
        assert (max(result["table"]["obj_box_col"][:3]) > 0) == want, name
        assert max(result["per_step"]["gt_col"]) == 0, name
        assert (sum(len(b) for b in obstacles(cache, name)[2]) == 6) == want, name
