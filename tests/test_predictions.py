"""The predictions file: round trip, atomic writing and one-line rejections naming token, field and expectation."""
from __future__ import annotations

import json
import logging
import os

import numpy as np
import pytest

from ddeval.errors import InputError, OutputExistsError
from ddeval.eval.predictions import load_predictions, make_meta, write_predictions

TOKENS = ["tokA", "tokB"]


def _box(**over):
    box = {"translation": [1.0, 2.0, 0.5], "size": [1.9, 4.5, 1.6], "rotation": [1.0, 0.0, 0.0, 0.0],
           "velocity": [0.5, 0.0], "detection_name": "car", "detection_score": 0.9, "attribute_name": ""}
    box.update(over)
    return box


def _results():
    rng = np.random.default_rng(0)
    return {
        "tokA": {"plan": rng.normal(size=(6, 2)), "candidates": rng.normal(size=(3, 6, 2)),
                 "scores": np.array([0.2, 0.5, 0.3]), "command": [0, 1, 0],
                 "detection": [_box(), _box(detection_name="pedestrian", size=[0.6, 0.7, 1.8])],
                 "map": [{"label": "divider", "points": [[0, 0], [0, 10], [1, 20]], "score": 0.7}],
                 "motion": {"trajectories": rng.normal(size=(2, 6, 12, 2)), "probabilities": np.full((2, 6), 1 / 6)}},
        "tokB": {"plan": np.zeros((6, 2)), "command": 2},
    }


def _write_raw(path, data):
    with open(path, "w") as f:
        json.dump(data, f)
    return str(path)


def _raw(**result_over):
    res = {"tokA": {"plan": [[0.0, float(i)] for i in range(6)]}, "tokB": {"plan": [[0.0, 0.0]] * 6}}
    res["tokA"].update(result_over)
    return {"meta": make_meta("m"), "results": res}


def test_round_trip(tmp_path):
    path = tmp_path / "p.json"
    written = write_predictions(str(path), make_meta("toy", checkpoint="c.pt", config="cfg.py"), _results())
    preds = load_predictions(str(path), expected_tokens=TOKENS)
    assert preds.tokens == TOKENS and preds.missing == ()
    a = preds.results["tokA"]
    np.testing.assert_array_equal(a.plan, _results()["tokA"]["plan"])
    assert a.command == 1 and preds.results["tokB"].command == 2
    assert a.candidates.shape == (3, 6, 2) and a.motion_trajectories.shape == (2, 6, 12, 2)
    assert a.map_labels == ["divider"] and a.map_points[0].shape == (3, 2)
    assert preds.plans().shape == (2, 6, 2) and list(preds.commands()) == [1, 2]
    sub = preds.detection_submission()
    assert list(sub["results"]) == ["tokA"] and sub["results"]["tokA"][0]["sample_token"] == "tokA"
    assert written.meta == preds.meta and preds.meta["inputs"]["command_source"] == "gt_future"
    assert os.listdir(tmp_path) == ["p.json"]


def test_write_refuses_existing_and_leaves_nothing_on_failure(tmp_path):
    path = tmp_path / "p.json"
    write_predictions(str(path), make_meta("toy"), _results())
    with pytest.raises(OutputExistsError):
        write_predictions(str(path), make_meta("toy"), _results())
    bad = _results()
    bad["tokB"]["plan"] = np.zeros((5, 2))
    other = tmp_path / "q.json"
    with pytest.raises(InputError, match="tokB"):
        write_predictions(str(other), make_meta("toy"), bad)
    assert sorted(os.listdir(tmp_path)) == ["p.json"]  # no q.json, no temporary file
    before = path.read_bytes()
    with pytest.raises(InputError):
        write_predictions(str(path), make_meta("toy"), bad, overwrite=True)
    assert path.read_bytes() == before


def test_missing_and_extra_tokens(tmp_path, caplog):
    path = _write_raw(tmp_path / "p.json", _raw())
    with pytest.raises(InputError, match=r"1 missing, first 'tokC'"):
        load_predictions(path, expected_tokens=TOKENS + ["tokC"])
    with caplog.at_level(logging.WARNING, logger="ddeval"):
        preds = load_predictions(path, expected_tokens=TOKENS + ["tokC"], allow_missing=True)
    assert preds.missing == ("tokC",) and "1 of 3 expected sample tokens are missing" in caplog.text
    with pytest.raises(InputError, match=r"1 unexpected token\(s\), first 'tokB'"):
        load_predictions(path, expected_tokens=["tokA"])


def _meta(**over):
    meta = make_meta("m")
    meta.update(over)
    return meta


@pytest.mark.parametrize("data, pattern", [
    ({"meta": _meta(schema_version=2), "results": {}}, r"meta\.schema_version: expected 1"),
    ({"meta": _meta(frame="ego"), "results": {}}, r"meta\.frame: expected 'lidar'.*found 'ego'"),
    ({"meta": _meta(dt=0.1), "results": {}}, r"meta\.dt: expected 0\.5 s, found 0\.1"),
    ({"meta": _meta(horizon=8), "results": {}}, r"meta\.horizon: expected 6, found 8"),
    ({"meta": {k: v for k, v in make_meta("m").items() if k != "model"}, "results": {}}, r"meta\.model: expected "
                                                                                         "present, found <missing>"),
    ({"meta": _meta(inputs={"camera": True, "ego_status": False, "command": True, "command_source": "none"}),
      "results": {}}, r"command_source: expected 'none' exactly when"),
    ({"results": {}}, r"exactly 'meta' and 'results'"),
    (_raw(plan=[[0, 0]] * 5), r"results\['tokA'\]\.plan: expected waypoints of shape \(6, 2\), found shape \(5, 2\)"),
    (_raw(plan=[[0, "a"]] * 6), r"results\['tokA'\]\.plan: expected .* numbers, found <string values>"),
    (_raw(plan=[[0, 0]] * 5 + [[0]]), r"results\['tokA'\]\.plan: .*ragged"),
    (_raw(plan=[[True, False]] * 6), r"results\['tokA'\]\.plan: .*true/false"),
    (_raw(plan=None), r"results\['tokA'\]\.plan: expected waypoints \(6, 2\) numbers, found <NoneType>"),
    (_raw(candidates=[[[0, 0]] * 6], scores=[0.1, 0.2]), r"\.scores: expected scores of shape \(1,\), "
                                                         r"found shape \(2,\)"),
    (_raw(command=3), r"\.command: expected index 0 \(right\)"),
    (_raw(command=[1, 1, 0]), r"\.command: expected a one-hot"),
    (_raw(detection=[_box(detection_name="lorry")]), r"detection\[0\]\.detection_name: expected one of"),
    (_raw(detection=[_box(size=[1, 0, 1])]), r"detection\[0\]\.size: expected positive"),
    (_raw(detection=[{k: v for k, v in _box().items() if k != "velocity"}]), r"missing \['velocity'\]"),
    (_raw(detection=[_box(sample_token="tokB")]), r"detection\[0\]\.sample_token: expected 'tokA'"),
    (_raw(map=[{"label": "lane", "points": [[0, 0], [1, 1]], "score": 1.0}]), r"map\[0\]\.label: expected one of"),
    (_raw(map=[{"label": "divider", "points": [[0, 0]], "score": 1.0}]), r"map\[0\]\.points: expected at least 2"),
    (_raw(motion={"trajectories": [], "probabilities": []}), r"\.motion: expected to come with 'detection'"),
    (_raw(detection=[_box()], motion={"trajectories": np.zeros((2, 6, 12, 2)).tolist(),
                                      "probabilities": np.zeros((2, 6)).tolist()}),
     r"motion\.trajectories: expected trajectories of shape \(1, \*, 12, 2\), found shape \(2, 6, 12, 2\)"),
    (_raw(velocity=1), r"unknown field\(s\) \['velocity'\]"),
])
def test_rejections_are_one_clear_line(tmp_path, data, pattern):
    path = _write_raw(tmp_path / "p.json", data)
    with pytest.raises(InputError, match=pattern) as info:
        load_predictions(path)
    assert "\n" not in str(info.value) and str(path) in str(info.value)


def test_not_json_and_nan(tmp_path):
    path = tmp_path / "p.json"
    path.write_text("{not json")
    with pytest.raises(InputError, match="not JSON"):
        load_predictions(str(path))
    text = json.dumps(_raw()).replace('[0.0, 3.0]', '[NaN, 3.0]')
    path.write_text(text)
    with pytest.raises(InputError, match="not JSON: non-standard JSON constant NaN"):
        load_predictions(str(path))
    with pytest.raises(InputError, match=r"results\['tokA'\]\.plan: expected finite numbers .* found inf at index "
                                         r"\(3, 0\)"):
        bad = _results()
        bad["tokA"]["plan"][3, 0] = np.inf
        write_predictions(str(tmp_path / "q.json"), make_meta("m"), bad)
    with pytest.raises(InputError, match="no such file"):
        load_predictions(str(tmp_path / "absent.json"))


# ------------------------------------------------------------------------------------------ meta.tasks
def _perception_results():
    """A stage-1 (detection + map, no planner) result per token."""
    div = {"label": "divider", "points": [[0, 0], [0, 10]], "score": 0.4}
    return {"tokA": {"detection": [_box()], "map": [div]}, "tokB": {"detection": [], "map": []}}


def test_perception_only_file_validates_and_round_trips(tmp_path):
    path = str(tmp_path / "p.json")
    meta = make_meta("stage1", command=False, command_source="none", tasks=["detection", "map"])
    write_predictions(path, meta, _perception_results())
    preds = load_predictions(path, expected_tokens=TOKENS)
    assert preds.tasks == ["detection", "map"] and preds.meta["tasks"] == ["detection", "map"]
    a = preds.results["tokA"]
    assert a.plan is None and a.detection[0]["detection_name"] == "car" and a.map_labels == ["divider"]
    assert preds.results["tokB"].detection == [] and "plan" not in json.loads(open(path).read())["results"]["tokA"]
    assert list(preds.detection_submission()["results"]) == TOKENS
    with pytest.raises(InputError, match="plans"):
        preds.plans()


def test_file_without_tasks_means_planning_plus_what_it_carries(tmp_path):
    path = str(tmp_path / "p.json")
    write_predictions(path, make_meta("toy"), _results())  # an old-style file: no meta.tasks
    preds = load_predictions(path)
    assert "tasks" not in preds.meta and preds.tasks == ["planning", "detection", "map", "motion"]
    assert load_predictions(_write_raw(tmp_path / "q.json", _raw())).tasks == ["planning"]
    explicit = write_predictions(str(tmp_path / "r.json"), make_meta("toy", tasks=["planning", "map"]),
                                 {"tokA": {"plan": np.zeros((6, 2)), "map": []}})
    assert load_predictions(explicit.path).tasks == ["planning", "map"]


@pytest.mark.parametrize("tasks, results, pattern", [
    (["planning", "detection"], {"tokA": {"detection": []}},
     r"results\['tokA'\]\.plan: expected \(6, 2\) absolute waypoints \(meta\.tasks includes 'planning'\), "
     r"found <missing>"),
    (None, {"tokA": {"detection": []}}, r"results\['tokA'\]\.plan: expected .* found <missing>"),
    (["detection"], {"tokA": {"detection": [], "plan": [[0, 0]] * 6}},
     r"results\['tokA'\]: expected only the fields of meta\.tasks \['detection'\], found field\(s\) \['plan'\]"),
    (["detection"], {"tokA": {"detection": [], "map": []}}, r"found field\(s\) \['map'\] of unlisted"),
    (["map"], {"tokA": {"map": [], "command": 2}}, r"found field\(s\) \['command'\] of unlisted"),
    ([], {}, r"meta\.tasks: expected a non-empty list"),
    ("detection", {}, r"meta\.tasks: expected a non-empty list"),
    (["detection", "lanes"], {}, r"meta\.tasks: expected task names .* found unknown \['lanes'\]"),
    (["map", "map"], {}, r"meta\.tasks: expected distinct task names"),
    (["map", "motion"], {}, r"meta\.tasks: expected 'detection' with 'motion'"),
])
def test_task_rejections_are_one_line(tmp_path, tasks, results, pattern):
    meta = make_meta("m", command=False, command_source="none")
    if tasks is not None:
        meta["tasks"] = tasks
    path = _write_raw(tmp_path / "p.json", {"meta": meta, "results": results})
    with pytest.raises(InputError, match=pattern) as info:
        load_predictions(path)
    assert "\n" not in str(info.value) and str(path) in str(info.value)
