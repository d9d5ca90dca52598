"""Published rows (module table == shared CSV) and comparison tables that never mix protocols in a column."""
from __future__ import annotations

import csv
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


def _hand_run(name, l2, col, fps=None):
    """A run dict with hand-set tables (L2 m, collision fractions) under the registry's sparsedrive card."""
    card = _run("sparsedrive")["protocol"]
    out = {"name": name, "protocol": card, "table": {"L2": list(l2), "obj_box_col": list(col)}}
    return dict(out, fps=fps) if fps is not None else out


def test_best_bold_second_underlined_and_fps():
    runs = [_hand_run("a", (0.1, 0.2, 0.3, 0.2), (0.001, 0.002, 0.003, 0.002), fps=5.0),
            _hand_run("b", (0.2, 0.2, 0.4, 0.3), (0.000, 0.004, 0.003, 0.0023), fps=9.0),
            _hand_run("c", (0.3, 0.5, 0.5, 0.4), (0.002, 0.001, 0.009, 0.005))]
    md = compare(runs, fmt="markdown")
    rows = {line.split(" | ")[0].strip("| "): line.strip("|").split(" | ")[1:] for line in md.splitlines()
            if line.startswith("| ") and not line.startswith("| method")}
    assert md.splitlines()[0].endswith("| FPS |")
    # L2 1s: a best, b second; L2 2s: a and b tie for best, c second; Col 1s (%): 0.00 b, 0.10 a, 0.20 c
    assert [rows[k][0] for k in "abc"] == ["**0.10**", "<u>0.20</u>", "0.30"]
    assert [rows[k][1] for k in "abc"] == ["**0.20**", "**0.20**", "<u>0.50</u>"]
    assert [rows[k][4] for k in "abc"] == ["<u>0.10</u>", "**0.00**", "0.20"]
    assert [rows[k][-1].strip(" |") for k in "abc"] == ["<u>5.0</u>", "**9.0**", "–"]  # higher FPS is better
    tex = compare(runs, fmt="latex")
    assert r"\textbf{0.10} & \underline{0.20}" not in tex  # marks are per column, not per row
    assert r"a & \textbf{0.10} & \textbf{0.20}" in tex and r"\underline{5.0} \\" in tex and "|c}" in tex
    plain = _csv(compare(runs, fmt="csv"))
    assert plain[0]["L2_1s[sparsedrive]"] == "0.10" and plain[1]["fps"] == "9.0" and plain[2]["fps"] == ""


def test_published_fps_and_other_protocols_listed_separately():
    run = _hand_run("ours", (0.2, 0.4, 0.7, 0.43), (0.0, 0.001, 0.002, 0.001))
    md = compare([run], published_rows(("DiffusionDrive", "SparseDrive", "VAD")), protocol="sparsedrive")
    main, other = md.split("Published rows under other protocols than 'sparsedrive'")
    assert "DiffusionDrive [1]" in main and "| FPS |" in main.splitlines()[0]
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
    doc = {"schema": "ddeval.metrics", "model": "m", "meta": {"fps": 12.5}, "planning": {"sparsedrive": run}}
    path = tmp_path / "metrics.json"
    path.write_text(__import__("json").dumps(doc))
    assert main(["compare", str(path), "--published", "--protocol", "sparsedrive"]) == 0
    out = capsys.readouterr().out
    assert "| m | " in out and "**12.5**" in out and "Published rows under other protocols" in out
