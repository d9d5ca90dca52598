"""Test seeds, paired comparisons and interval tables end to end on the tiny set: a deterministic planner's seed
files are identical and score with no spread; files of two runs are refused; `compare --paired` gives the known
difference against the GT oracle and refuses runs on other samples; `compare --ci` puts the intervals in every
format."""
from __future__ import annotations

import json
import os
import re

import pytest
from engine_utils import CONST_VEL, GT_ORACLE

from ddeval.cli import main

SEEDS = ("0", "1", "2")


def _run(*args: str) -> int:
    return main(["--quiet", *args])


@pytest.fixture(scope="module")
def runs(infos, tmp_path_factory):
    d = tmp_path_factory.mktemp("seeds")
    assert _run("test", CONST_VEL, "--data", infos, "--out", str(d / "cv.json"), "--device", "cpu",
                "--seeds", *SEEDS) == 0
    assert _run("test", GT_ORACLE, "--data", infos, "--out", str(d / "gt.json"), "--device", "cpu") == 0
    for name, pred in (("cv", "cv.seed0.json"), ("gt", "gt.json")):
        assert _run("score", "--pred", str(d / pred), "--gt", infos, "--out", str(d / f"score_{name}"),
                    "--bootstrap", "200") == 0
    return d


def _json(path) -> dict:
    with open(path) as f:
        return json.load(f)


def test_a_deterministic_planners_seed_files_are_identical(runs):
    files = [_json(runs / f"cv.seed{s}.json") for s in SEEDS]
    assert [f["meta"]["config_resolved"]["train"]["seed"] for f in files] == [0, 1, 2]
    assert files[0]["results"] == files[1]["results"] == files[2]["results"]


def test_seed_files_score_with_zero_spread_and_the_single_files_values(runs, infos, capsys):
    out = runs / "score_cv_seeds"
    assert _run("score", "--pred", *[str(runs / f"cv.seed{s}.json") for s in SEEDS], "--gt", infos,
                "--out", str(out), "--bootstrap", "200") == 0
    printed = capsys.readouterr().out
    assert "test seeds [0, 1, 2] (3 files of one run)" in printed and "events over seeds" in printed
    assert "interval of the mean (1 scene(s); only 1 scene(s)" in printed  # the tiny val: one scene
    doc, single = _json(out / "metrics.json"), _json(runs / "score_cv" / "metrics.json")
    for name, entry in doc["seeds"]["protocols"].items():
        assert entry["L2"]["std"] == [0.0] * 4 and entry["L2"]["mean"] == single["planning"][name]["table"]["L2"]
        assert entry["events"] == [single["planning"][name]["events"]] * 3
        plan = doc["planning"][name]
        assert plan["table_is_mean_over_seeds"] == 3 and "events" not in plan and plan["events_per_seed"]
    capsys.readouterr()
    assert _run("compare", str(out / "metrics.json"), "--protocol", "sparsedrive", "--ci") == 0
    assert "| constant_velocity (mean of 3 seeds) | A |" in capsys.readouterr().out


def test_files_of_two_runs_are_refused(runs, infos, capsys):
    code = _run("score", "--pred", str(runs / "cv.seed0.json"), str(runs / "gt.json"), "--gt", infos)
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "the same run" in err and "separately" in err


def test_paired_against_the_gt_oracle_is_the_runs_own_l2(runs, capsys):
    a, b = str(runs / "score_cv" / "metrics.json"), str(runs / "score_gt" / "metrics.json")
    assert _run("compare", a, b, "--paired", "--protocol", "uniad", "--format", "csv", "--bootstrap", "200") == 0
    rows = [r.split(",") for r in capsys.readouterr().out.strip().splitlines()]
    assert rows[0][:6] == ["protocol", "figure", "t", "A", "B", "A - B"]
    l2 = {r[2]: r for r in rows[1:] if r[1] == "L2 (m)"}
    table = _json(a)["planning"]["uniad"]["table"]["L2"]
    for c, t in enumerate(("1s", "2s", "3s", "avg")):
        assert float(l2[t][4]) == 0.0 and abs(float(l2[t][5]) - table[c]) < 1e-3  # B = GT: A - B = A


def test_paired_refuses_runs_on_other_samples(runs, infos, tmp_path, capsys):
    pred = _json(runs / "gt.json")
    dropped = sorted(pred["results"])[0]
    del pred["results"][dropped]
    (tmp_path / "fewer.json").write_text(json.dumps(pred))
    assert _run("score", "--pred", str(tmp_path / "fewer.json"), "--gt", infos, "--out", str(tmp_path / "s"),
                "--allow-missing", "--bootstrap", "0") == 0
    capsys.readouterr()
    code = _run("compare", str(runs / "score_cv" / "metrics.json"), str(tmp_path / "s" / "metrics.json"), "--paired")
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "the same" in err


@pytest.mark.parametrize("fmt,style,mark", [("md", "pm", r"\d ± \d"), ("md", "interval", r"\d \[\d+\.\d+, \d"),
                                            ("latex", "pm", r"\d \$\\pm\$ \d"), ("csv", "pm", r"\]_lo")])
def test_ci_tables_show_the_intervals_and_plain_tables_do_not(runs, capsys, fmt, style, mark):
    paths = [str(runs / f"score_{n}" / "metrics.json") for n in ("cv", "gt")]
    assert _run("compare", *paths, "--protocol", "sparsedrive", "--format", fmt, "--ci", style) == 0
    with_ci = capsys.readouterr().out
    assert _run("compare", *paths, "--protocol", "sparsedrive", "--format", fmt) == 0
    plain = capsys.readouterr().out
    assert re.search(mark, with_ci) and not re.search(mark, plain)
    assert os.path.exists(runs / "score_cv" / "per_sample_sparsedrive.csv")
