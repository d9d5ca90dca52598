"""Published rows (module table == shared CSV) and comparison tables that never mix protocols in a column."""
from __future__ import annotations

import csv
import json
import io
import math
import os

import numpy as np
import pytest

from ddeval.errors import InputError
from ddeval.eval.compare import compare
from ddeval.eval.published import (PERCEPTION_PROTOCOLS, PUBLISHED_PERCEPTION, PUBLISHED_PLANNING, known_protocol,
                                   published_rows)
from ddeval.metrics.planning import evaluate_planning

REF = "/work/shared/reference"


def _num(text):
    return None if text == "" else float(text)


@pytest.mark.skipif(not os.path.exists(os.path.join(REF, "published_nuscenes.csv")), reason="no reference folder")
def test_planning_table_matches_csv():
    with open(os.path.join(REF, "published_nuscenes.csv")) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(PUBLISHED_PLANNING)
    for r, p in zip(rows, PUBLISHED_PLANNING):
        assert (r["method"], r["input"], r["backbone"], r["source"], r["protocol_note"]) == (
            p.method, p.input, p.backbone, p.source, p.protocol_note)
        assert [float(r[f"l2_{k}"]) for k in ("1s", "2s", "3s", "avg")] == list(p.l2)
        assert [float(r[f"col_{k}"]) for k in ("1s", "2s", "3s", "avg")] == list(p.col)
        assert _num(r["fps"]) == p.fps


@pytest.mark.skipif(not os.path.exists(os.path.join(REF, "published_nuscenes_perception.csv")),
                    reason="no reference folder")
def test_perception_table_matches_csv():
    with open(os.path.join(REF, "published_nuscenes_perception.csv")) as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(PUBLISHED_PERCEPTION)
    for r, p in zip(rows, PUBLISHED_PERCEPTION):
        assert (r["method"], r["stage"], r["source"]) == (p.method, p.stage, p.source)
        assert {k: float(v) for k, v in r.items() if k not in ("method", "stage", "source") and v} == p.metrics
        assert set(p.metrics) <= set(PERCEPTION_PROTOCOLS)


def test_every_row_names_a_known_protocol():
    for r in PUBLISHED_PLANNING:
        assert known_protocol(r.l2_protocol) and known_protocol(r.col_protocol)
        if "pre-release" in r.protocol_note:
            assert (r.l2_protocol, r.col_protocol) == ("sparsedrive", "sparsedrive_prerelease")
    assert [r.method for r in PUBLISHED_PLANNING if not r.verified] == ["OccNet"]
    with pytest.raises(KeyError):
        published_rows(("NoSuchMethod",))


def _run(protocol, name="ours"):
    rng = np.random.default_rng(0)
    gt = rng.normal(0, 1, (12, 6, 2)).cumsum(1)
    boxes = [[np.array([[3.0, 4.0, 0.0, 4.0, 2.0, 1.5, 0.0]])] * 6 for _ in range(12)]
    res = evaluate_planning(gt + rng.normal(0, 0.3, gt.shape), gt, np.ones((12, 6)), boxes, protocol=protocol)
    return dict(res.to_dict(), name=name)


def _csv(text):
    return list(csv.DictReader(io.StringIO(text)))


def test_columns_are_per_protocol_and_units_are_converted():
    sd, st = _run("sparsedrive"), _run("stp3")
    rows = _csv(compare([sd, st], published_rows(("DiffusionDrive", "SparseDrive", "ST-P3")), fmt="csv"))
    by = {r["method"]: r for r in rows}
    dd = by["DiffusionDrive"]
    assert dd["L2_1s[sparsedrive]"] == "0.27" and dd["Col_3s[sparsedrive]"] == "0.16"
    # SparseDrive's paper collision numbers come from the pre-release code: their own column, not sparsedrive's
    sdp = by["SparseDrive"]
    assert sdp["Col_3s[sparsedrive]"] == "" and sdp["Col_3s[sparsedrive_prerelease]"] == "0.18"
    assert by["ST-P3"]["L2_1s[sparsedrive]"] == "" and by["ST-P3"]["L2_avg[stp3]"] == "2.11"
    ours = by["ours"]
    assert ours["kind"] == "run"
    assert float(ours["L2_3s[sparsedrive]"]) == pytest.approx(sd["table"]["L2"][2], abs=0.005)
    assert float(ours["Col_avg[stp3]"]) == pytest.approx(100 * st["table"]["obj_box_col"][3], abs=0.005)
    md = compare([sd], "all", fmt="markdown")
    assert "L2 1s (m) [sparsedrive]" in md and "Col avg (%) [uniad]" in md and "Column groups are protocols:" in md
    assert "OccNet [" in md and "(unverified protocol)" in md
    tex = compare([sd], published_rows(("VAD",)), fmt="latex")
    assert r"\multicolumn{4}{c}{Col (\%), \texttt{vad}}" in tex and r"\texttt{sparsedrive}" in tex


def test_refuses_to_mix_protocols_in_a_column():
    sd = _run("sparsedrive")
    changed = dict(sd, protocol=dict(sd["protocol"], ego_length=4.5))
    with pytest.raises(InputError, match=r"differing in \['ego_length'\].*cannot share a column"):
        compare([changed], published_rows(("DiffusionDrive",)))
    # a card of the same version written before a field was added to the card class shares the column...
    older = dict(sd, protocol={k: v for k, v in sd["protocol"].items() if k != "yaw_rule"}, name="older")
    assert "| older |" in compare([older, sd], published_rows(("DiffusionDrive",)))
    # ...in either order, also for a custom card (compared with the first one seen)
    new_custom = dict(sd, protocol=dict(sd["protocol"], name="mine"), name="new")
    old_custom = dict(older, protocol=dict(older["protocol"], name="mine"), name="old")
    for runs in ([old_custom, new_custom], [new_custom, old_custom]):
        assert "| old |" in compare(runs)
    # ...but not with another version
    bumped = dict(older, protocol=dict(older["protocol"], version="0.9"))
    with pytest.raises(InputError, match=r"differing in \['version', 'yaw_rule'\]"):
        compare([bumped], published_rows(("DiffusionDrive",)))
    custom = dict(sd, protocol=dict(sd["protocol"], name="mine", ego_length=4.5), name="a")
    other = dict(custom, protocol=dict(custom["protocol"], ego_length=5.0), name="b")
    assert "[mine]" in compare([custom])
    with pytest.raises(InputError, match="cannot share a column"):
        compare([custom, other])
    with pytest.raises(InputError, match="given twice"):
        compare([sd, sd])
    with pytest.raises(InputError, match="fmt"):
        compare([sd], fmt="html")
    assert not math.isnan(float(_csv(compare([("x", sd)], fmt="csv"))[0]["L2_1s[sparsedrive]"]))


#: metrics.json data blocks: ddeval's synthetic mini val (seed 0) and the full nuScenes val of the published rows.
SYNTH = {"dataset": "ddeval-synthetic", "synthetic_seed": 0, "synthetic_preset": "mini", "version": "v1.0-mini",
         "split": "val", "samples": 81, "scored": 81}
NUSC_VAL = {"dataset": "nuScenes", "version": "v1.0-trainval", "split": "val", "samples": 6019, "scored": 6019}


def _hand_run(name, l2, col, fps=None, data=SYNTH):
    """A run dict with hand-set tables (L2 m, collision fractions) under the registry's sparsedrive card."""
    card = _run("sparsedrive")["protocol"]
    out = {"name": name, "protocol": card, "table": {"L2": list(l2), "obj_box_col": list(col)}, "data": data}
    return dict(out, fps=fps) if fps is not None else out


def _md_rows(md):
    """{row label: (data marker, [cells])} of the first Markdown table in ``md``."""
    lines = md.split("\n\n")[1].splitlines()
    cells = [line.strip("|").split(" | ") for line in lines[2:]]
    return {c[0].strip(): (c[1].strip(), [x.strip() for x in c[2:]]) for c in cells}


def test_best_bold_second_underlined_and_fps():
    runs = [_hand_run("a", (0.1, 0.2, 0.3, 0.2), (0.001, 0.002, 0.003, 0.002), fps=5.0),
            _hand_run("b", (0.2, 0.2, 0.4, 0.3), (0.000, 0.004, 0.003, 0.0023), fps=9.0),
            _hand_run("c", (0.3, 0.5, 0.5, 0.4), (0.002, 0.001, 0.009, 0.005))]
    md = compare(runs, fmt="markdown")
    rows = {k: v for k, (_, v) in _md_rows(md).items()}
    assert md.splitlines()[0] == ("Data: [A] ddeval-synthetic (seed 0, preset mini) v1.0-mini val, 81 samples "
                                  "(all rows).")
    assert md.splitlines()[2].startswith("| method | data | L2 1s") and md.splitlines()[2].endswith("| FPS |")
    # L2 1s: a best, b second; L2 2s: a and b tie for best, c second; Col 1s (%): 0.00 b, 0.10 a, 0.20 c
    assert [rows[k][0] for k in "abc"] == ["**0.10**", "<u>0.20</u>", "0.30"]
    assert [rows[k][1] for k in "abc"] == ["**0.20**", "**0.20**", "<u>0.50</u>"]
    assert [rows[k][4] for k in "abc"] == ["<u>0.10</u>", "**0.00**", "0.20"]
    assert [rows[k][-1] for k in "abc"] == ["<u>5.0</u>", "**9.0**", "–"]  # higher FPS is better
    tex = compare(runs, fmt="latex")
    assert r"\textbf{0.10} & \underline{0.20}" not in tex  # marks are per column, not per row
    assert r"a & A & \textbf{0.10} & \textbf{0.20}" in tex and r"\underline{5.0} \\" in tex and "|c}" in tex
    assert tex.startswith("% Data: [A] ddeval-synthetic (seed 0, preset mini)")
    plain = _csv(compare(runs, fmt="csv"))
    assert plain[0]["L2_1s[sparsedrive]"] == "0.10" and plain[1]["fps"] == "9.0" and plain[2]["fps"] == ""


def test_published_fps_and_other_protocols_listed_separately():
    run = _hand_run("ours", (0.2, 0.4, 0.7, 0.43), (0.0, 0.001, 0.002, 0.001))
    md = compare([run], published_rows(("DiffusionDrive", "SparseDrive", "VAD")), protocol="sparsedrive")
    main, other = md.split("Published rows under other protocols than 'sparsedrive'")
    assert "DiffusionDrive [1]" in main and "| FPS |" in main.splitlines()[2]
    assert "[vad]" not in main and "[sparsedrive_prerelease]" not in main  # main table: one protocol only
    assert "VAD [" in other and "SparseDrive [" in other and "[vad]" in other
    assert "[sparsedrive_prerelease]" in other  # SparseDrive's collision numbers keep their own protocol
    assert "VAD [" not in main and "| SparseDrive [" not in main
    rows = _csv(compare([run], published_rows(("DiffusionDrive", "VAD")), fmt="csv", protocol="sparsedrive"))
    assert {r["method"]: r["kind"] for r in rows} == {"DiffusionDrive": "published", "ours": "run",
                                                      "VAD": "published (other protocol)"}
    assert rows[0]["fps"] == "8.2"
    with pytest.raises(InputError, match="compare: protocol"):
        compare([run], protocol="nope")
    with pytest.raises(InputError, match="cannot share a column"):  # the refusal still holds with --protocol
        compare([dict(run, protocol=dict(run["protocol"], ego_length=4.5))], "all", protocol="sparsedrive")


def test_cli_compare_reads_fps_from_meta(tmp_path, capsys):
    from ddeval.cli import main

    run = _hand_run("m", (0.2, 0.4, 0.7, 0.43), (0.0, 0.001, 0.002, 0.001))
    doc = {"schema": "ddeval.metrics", "model": "m", "meta": {"fps": 12.5}, "data": NUSC_VAL,
           "planning": {"sparsedrive": run}}
    path = tmp_path / "metrics.json"
    path.write_text(__import__("json").dumps(doc))
    assert main(["compare", str(path), "--published", "--protocol", "sparsedrive"]) == 0
    out = capsys.readouterr().out
    assert "| m | " in out and "**12.5**" in out and "Published rows under other protocols" in out


def test_runs_on_other_data_are_never_ranked_with_published_rows():
    # a synthetic-mini run with 0.00 collisions and a lower L2 than every published row: nothing of it is marked
    run = _hand_run("ours", (0.10, 0.20, 0.30, 0.20), (0.0, 0.0, 0.0, 0.0), fps=50.0)
    md = compare([run], published_rows(("DiffusionDrive", "SparseDrive (released code)", "VAD")),
                 protocol="sparsedrive")
    assert md.splitlines()[0] == (
        "Rows on different data; best / second are marked only among rows on the same data: [A] nuScenes "
        "v1.0-trainval val, 6019 samples (2 rows); [B] ddeval-synthetic (seed 0, preset mini) v1.0-mini val, "
        "81 samples (1 row).")
    rows = _md_rows(md)
    assert rows["ours"] == ("B", ["0.10", "0.20", "0.30", "0.20", "0.00", "0.00", "0.00", "0.00", "50.0"])
    # the published rows are still ranked among themselves: DiffusionDrive's L2 1s 0.27 beats 0.30, its FPS is alone
    dd, sd = rows["DiffusionDrive [1]"], rows["SparseDrive (released code) [2]"]
    assert dd[0] == sd[0] == "A"
    assert (dd[1][0], sd[1][0]) == ("**0.27**", "<u>0.30</u>") and dd[1][8] == "8.2"
    assert (dd[1][6], sd[1][6]) == ("**0.16**", "<u>0.23</u>")  # Col 3s
    csv_rows = {r["method"]: r for r in _csv(compare([run], published_rows(("DiffusionDrive",)), fmt="csv"))}
    assert csv_rows["ours"]["data"] == "ddeval-synthetic (seed 0, preset mini) v1.0-mini val, 81 samples"
    assert csv_rows["DiffusionDrive"]["data"] == "nuScenes v1.0-trainval val, 6019 samples"


def test_a_run_on_nuscenes_val_is_ranked_with_the_published_rows():
    run = _hand_run("ours", (0.20, 0.50, 0.85, 0.52), (0.0001, 0.0002, 0.001, 0.0004), data=NUSC_VAL)
    md = compare([run], published_rows(("DiffusionDrive",)), protocol="sparsedrive")
    assert md.splitlines()[0] == "Data: [A] nuScenes v1.0-trainval val, 6019 samples (all rows)."
    rows = _md_rows(md)
    assert rows["ours"][1][:4] == ["**0.20**", "**0.50**", "**0.85**", "**0.52**"]
    assert rows["DiffusionDrive [1]"][1][:4] == ["<u>0.27</u>", "<u>0.54</u>", "<u>0.90</u>", "<u>0.57</u>"]
    # a part of val (scored < samples) is other data
    part = dict(NUSC_VAL, scored=3000)
    md = compare([_hand_run("ours", (0.2, 0.5, 0.85, 0.52), (0, 0, 0, 0), data=part)], published_rows(("VAD",)))
    assert "[B] nuScenes v1.0-trainval val, 3000 of 6019 samples (1 row)" in md.splitlines()[0]


def test_old_metrics_without_data_are_unknown_and_never_ranked():
    old = [_hand_run(n, (v, v, v, v), (0, 0, 0, 0), data=None) for n, v in (("old1", 0.1), ("old2", 0.2))]
    new = [_hand_run(n, (v, v, v, v), (0, 0, 0, 0)) for n, v in (("new1", 0.3), ("new2", 0.4))]
    md = compare(old + new)
    assert md.splitlines()[0] == (
        "Rows on different data; best / second are marked only among rows on the same data: [?] unknown data "
        "(metrics.json without a 'data' block: re-run `ddeval score`) (2 rows, not ranked); [A] ddeval-synthetic "
        "(seed 0, preset mini) v1.0-mini val, 81 samples (2 rows).")
    rows = _md_rows(md)
    assert rows["old1"] == ("?", ["0.10"] * 4 + ["0.00"] * 4) and rows["old2"] == ("?", ["0.20"] * 4 + ["0.00"] * 4)
    assert rows["new1"][1][0] == "**0.30**" and rows["new2"][1][0] == "<u>0.40</u>"
    # the same model name on two different data: two rows, never merged
    same = [_hand_run("m", (0.1,) * 4, (0,) * 4),
            _hand_run("m", (0.3,) * 4, (0,) * 4, data=dict(SYNTH, synthetic_seed=1))]
    plain = _csv(compare(same, fmt="csv"))
    assert [(r["data"].split(" v1.0")[0], r["L2_1s[sparsedrive]"]) for r in plain] == [
        ("ddeval-synthetic (seed 0, preset mini)", "0.10"), ("ddeval-synthetic (seed 1, preset mini)", "0.30")]
    assert "**" not in compare(same)  # one row per data: nothing to rank


def test_dataroot_origin_from_the_generators_own_files(tmp_path):
    from ddeval.data.origin import dataroot_origin
    from ddeval.eval.data_ref import data_block
    from ddeval.synthetic.tables import category_table

    root = tmp_path / "synthetic"
    (root / "v1.0-mini").mkdir(parents=True)
    (root / "v1.0-mini" / "category.json").write_text(json.dumps(category_table()))
    got = dataroot_origin(str(root), "v1.0-mini")
    assert (got["dataset"], got["synthetic_seed"]) == ("ddeval-synthetic", None)  # tables only: seed unknown
    (root / "synthetic_summary.json").write_text(json.dumps({"seed": 7, "preset": "tiny"}))
    got = dataroot_origin(str(root), "v1.0-mini")
    assert (got["dataset"], got["synthetic_seed"], got["synthetic_preset"]) == ("ddeval-synthetic", 7, "tiny")
    real = tmp_path / "real"
    (real / "v1.0-mini").mkdir(parents=True)
    (real / "v1.0-mini" / "category.json").write_text(json.dumps(
        [{"token": "1", "name": "human.pedestrian.adult", "description": "Adult subcategory.", "index": 2}]))
    assert dataroot_origin(str(real), "v1.0-mini")["dataset"] == "nuScenes"
    assert dataroot_origin(str(tmp_path / "none"), "v1.0-mini")["dataset"] == "unknown"
    # a GT cache index written before create-data recorded the dataset: read from its dataroot when it exists
    block = data_block({"dataroot": str(root), "version": "v1.0-mini"}, "val", 81, 81)
    assert block == {"dataset": "ddeval-synthetic", "synthetic_seed": 7, "synthetic_preset": "tiny",
                     "version": "v1.0-mini", "split": "val", "samples": 81, "scored": 81,
                     "origin_signal": "synthetic_summary.json"}
    gone = data_block({"dataroot": str(tmp_path / "gone"), "version": "v1.0-mini"}, "val", 81, 80)
    assert (gone["dataset"], gone["scored"]) == ("unknown", 80)


def test_score_writes_the_data_block_and_compare_shows_it(tiny_root, tmp_path, capsys):
    from ddeval.cli import main
    from ddeval.data.convert import create_data
    from ddeval.data.gt_cache import load_gt_cache
    from ddeval.eval.predictions import make_meta, write_predictions

    infos = str(tmp_path / "infos")
    create_data(tiny_root, "v1.0-mini", infos, workers=1, progress=False)
    cache = load_gt_cache(infos, "val")
    assert cache.meta["source"]["dataset"] == "ddeval-synthetic" and cache.meta["source"]["synthetic_seed"] == 0
    pred, out = str(tmp_path / "cv.json"), str(tmp_path / "score")
    results = {t: {"plan": (np.arange(1, 7)[:, None] * cache[t].ego_fut[0]).tolist()} for t in cache.tokens}
    write_predictions(pred, make_meta("cv", camera=False, command=False, command_source="none"), results)
    assert main(["score", "--pred", pred, "--gt", infos, "--protocol", "sparsedrive", "--out", out]) == 0
    doc = json.loads(open(os.path.join(out, "metrics.json")).read())
    assert doc["data"] == {"dataset": "ddeval-synthetic", "synthetic_seed": 0, "synthetic_preset": "tiny",
                           "version": "v1.0-mini", "split": "val", "samples": len(cache), "scored": len(cache),
                           "origin_signal": "synthetic_summary.json"}
    capsys.readouterr()
    assert main(["compare", os.path.join(out, "metrics.json"), "--published", "--protocol", "sparsedrive"]) == 0
    text = capsys.readouterr().out
    n = sum(r.l2_protocol == r.col_protocol == "sparsedrive" for r in PUBLISHED_PLANNING)
    assert text.startswith("Rows on different data; best / second are marked only among rows on the same data: "
                           f"[A] nuScenes v1.0-trainval val, 6019 samples ({n} rows); [B] ddeval-synthetic (seed 0, "
                           "preset tiny) v1.0-mini val, 10 samples (1 row).\n")
    line = next(x for x in text.splitlines() if x.startswith("| cv |"))
    assert line.split(" | ")[1] == "B" and "**" not in line and "<u>" not in line


def _mm(avg, d, ks, proto="sparsedrive"):
    """A metrics.json ``multimode`` block with a min-over-K L2 avg under ``proto``, D (fraction) and K values."""
    return {"K": ks[0] if len(ks) == 1 else None, "K_values": ks, "diversity": {"D": d},
            "min_over_k_l2": {"protocols": {proto: {"table": [0.0, 0.0, 0.0, avg]}}}}


TIMING = {"schema": "ddeval.planning_module_time", "schema_version": 1,
          "settings": {"device": "cpu", "threads": 1, "batch_size": 1, "warmup": 10, "runs": 60,
                       "statistic": "median"},
          "models": {"dd": {"time_ms": {"median": 5.2}, "parameters": 1234567},
                     "cv": {"time_ms": {"median": 0.05}, "parameters": 0}}}


def test_multimode_and_timing_columns():
    plain = [_hand_run("dd", (0.1, 0.2, 0.3, 0.2), (0.001, 0.002, 0.003, 0.002)),
             _hand_run("sd", (0.2, 0.2, 0.4, 0.3), (0.0, 0.004, 0.003, 0.0023)),
             _hand_run("cv", (0.3, 0.5, 0.5, 0.4), (0.002, 0.001, 0.009, 0.005))]
    before = compare(plain, published_rows(("DiffusionDrive",)), protocol="sparsedrive")
    assert "minL2" not in before and "D (%)" not in before and "Other columns" not in before
    runs = [dict(plain[0], multimode=_mm(0.12, 0.43, [20])), dict(plain[1], multimode=_mm(0.15, 0.2, [6])),
            plain[2]]
    md = compare(runs, published_rows(("DiffusionDrive",)), protocol="sparsedrive", timing=TIMING)
    head = md.split("\n\n")[1].splitlines()[0]
    assert head.endswith("| minL2 avg (m) [sparsedrive] | D (%) | K | plan time (ms) | plan params (M) | FPS |")
    rows = {k: v for k, (_, v) in _md_rows(md).items()}
    assert rows["dd"][8:] == ["**0.12**", "**43.0**", "20", "<u>5.200</u>", "<u>1.235</u>", "–"]
    assert rows["sd"][8:] == ["<u>0.15</u>", "<u>20.0</u>", "6", "–", "–", "–"]
    assert rows["cv"][8:] == ["–", "–", "–", "**0.050**", "**0.000**", "–"]  # a baseline: time and params only
    assert rows["DiffusionDrive [1]"][8:] == ["–"] * 5 + ["8.2"]
    # the columns before the new ones are those of the table without them
    assert [v[:8] for v in rows.values()] == [v[:8] for v in {k: v for k, (_, v) in _md_rows(before).items()}
                                              .values()]
    assert "- D: mode diversity of all K candidates, DiffusionDrive Eq. 1" in md and "median of 60 runs" in md
    plain_csv = _csv(compare(runs, fmt="csv", timing=TIMING))
    assert (plain_csv[0]["minL2_avg[sparsedrive]"], plain_csv[0]["D_pct"], plain_csv[0]["K"],
            plain_csv[2]["plan_time_ms"], plain_csv[2]["plan_params_M"]) == ("0.12", "43.0", "20", "0.050", "0.000")
    tex = compare(runs, fmt="latex", timing=TIMING)
    assert r"\mathcal{D}" in tex and "lc|cccc|cccc|c|c|c|c|c}" in tex


def test_bad_timing_is_one_clear_error(tmp_path, capsys):
    from ddeval.cli import main

    run = _hand_run("m", (0.2, 0.4, 0.7, 0.43), (0.0, 0.001, 0.002, 0.001))
    with pytest.raises(InputError, match=r"--timing: expected models named like the runs \(m\), found models cv, "
                                         r"dd; name each benchmark model"):
        compare([run], timing=TIMING)
    metrics = tmp_path / "metrics.json"
    metrics.write_text(json.dumps({"schema": "ddeval.metrics", "model": "m", "data": SYNTH,
                                   "planning": {"sparsedrive": run}}))
    cases = {"not json {": "a planning-module timing JSON, found JSONDecodeError",
             json.dumps({"schema": "ddeval.metrics"}): "schema: expected 'ddeval.planning_module_time'",
             json.dumps(dict(TIMING, settings=dict(TIMING["settings"], runs=20))): r"settings.runs: expected an "
                                                                                   r"integer >= 50",
             json.dumps(dict(TIMING, models={"m": {"time_ms": {"median": -1}, "parameters": 3}})):
                 r"models.m.time_ms.median: expected a positive number of milliseconds, found -1",
             json.dumps(dict(TIMING, models={"m": {"time_ms": {"median": 1.0}, "parameters": 2.5}})):
                 r"models.m.parameters: expected a non-negative integer, found 2.5"}
    for i, (text, message) in enumerate(cases.items()):
        bad = tmp_path / f"timing{i}.json"
        bad.write_text(text)
        assert main(["compare", str(metrics), "--timing", str(bad)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"--timing {bad}" in err[0], err
        assert __import__("re").search(message, err[0]), (message, err[0])
    good = tmp_path / "timing.json"
    good.write_text(json.dumps(dict(TIMING, models={"m": {"time_ms": {"median": 1.0}, "parameters": 3}})))
    assert main(["compare", str(metrics), "--timing", str(good)]) == 0
    assert "| m | A |" in capsys.readouterr().out
