"""The scene bootstrap: the vectorised resampled figures equal each protocol's own aggregation run on the
resampled samples (same draws, a naive loop), a hand-computed two-scene case, and `ddeval score` end to end."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from ddeval.eval.bootstrap import (figure_values, format_events, paired_intervals, percentile_interval,
                                   planning_events, protocol_intervals, resample_counts, resampled_means, scene_index)
from ddeval.eval.paired import _signed, run_labels
from ddeval.metrics.planning_results import REPORT_KEYS, aggregate
from ddeval.metrics.protocols import PROTOCOLS, get_protocol
from ddeval.vocab import COMMANDS


def _case(seed: int = 0, scenes: int = 7):
    """Random per-step L2 (n, 6) float32 and flags, scenes of 3-9 samples, a per-sample frame of them."""
    rng = np.random.default_rng(seed)
    sizes = rng.integers(3, 10, scenes)
    scene = np.repeat(np.arange(scenes), sizes)
    n = len(scene)
    err = np.abs(rng.normal(1.0, 0.7, (n, 6))).astype(np.float32)
    flags = {k: rng.random((n, 6)) < 0.15 for k in REPORT_KEYS}
    cmd = rng.integers(0, 3, n)
    data = {"index": np.arange(n), "token": [f"t{i}" for i in range(n)], "scene_token": [f"s{s}" for s in scene],
            "evaluated": True, "command": np.asarray(COMMANDS, dtype=object)[cmd]}
    data.update({f"L2_{j + 1}": err[:, j].astype(np.float64) for j in range(6)})
    data.update({f"{k}_{j + 1}": f[:, j].astype(np.float64) for k, f in flags.items() for j in range(6)})
    return err, flags, scene, pd.DataFrame(data)


@pytest.mark.parametrize("name", list(PROTOCOLS))
def test_vectorised_resamples_equal_the_protocols_own_aggregation_on_resampled_samples(name):
    card = get_protocol(name)
    err, flags, scene, frame = _case()
    counts = resample_counts(scene.max() + 1, 40, seed=3)
    values = figure_values(card, frame)
    ids, s = scene_index(frame["scene_token"])
    assert s == scene.max() + 1 and np.array_equal(ids, scene)
    fast = {k: resampled_means(v, ids, counts) for k, v in values.items()}
    for b in range(len(counts)):  # the naive loop: rebuild the resampled data set, aggregate it as the card does
        rows = np.concatenate([np.nonzero(scene == sc)[0] for sc in range(s) for _ in range(counts[b, sc])])
        _, native = aggregate(card, err[rows], {k: f[rows] for k, f in flags.items()})
        for key, table in native.items():
            np.testing.assert_allclose(fast[key][b], table, rtol=2e-6, atol=1e-7, err_msg=f"{name} {key} {b}")
    _, native = aggregate(card, err, flags)  # the full-data means are the native tables
    for key, table in native.items():
        np.testing.assert_allclose(values[key].mean(0), table, rtol=2e-6, atol=1e-7)


def test_resample_counts_are_seeded_scene_draws():
    a, b = resample_counts(5, 200, 1), resample_counts(5, 200, 1)
    assert np.array_equal(a, b) and not np.array_equal(a, resample_counts(5, 200, 2))
    assert a.shape == (200, 5) and (a.sum(1) == 5).all() and abs(a.mean() - 1.0) < 0.1


def test_two_scene_case_by_hand():
    """Scene A: one sample 0, scene B: one sample 1. A resample draws B k ~ Bin(2, 1/2) times: mean k / 2."""
    counts = resample_counts(2, 4000, 0)
    stats = resampled_means(np.array([[0.0], [1.0]]), np.array([0, 1]), counts)
    np.testing.assert_array_equal(stats[:, 0], counts[:, 1] / 2)
    assert abs((stats[:, 0] == 0.5).mean() - 0.5) < 0.03
    iv = percentile_interval(stats)
    assert iv["lo"] == [0.0] and iv["hi"] == [1.0] and iv["resamples_defined"] == 4000
    # a group present in one scene only: resamples without that scene are left out
    g = resampled_means(np.array([[0.0], [1.0]]), np.array([0, 1]), counts, select=np.array([False, True]))
    assert np.isnan(g[counts[:, 1] == 0]).all() and (g[counts[:, 1] > 0] == 1.0).all()


def test_protocol_intervals_cover_the_value_and_count_events():
    card = get_protocol("sparsedrive")
    _, flags, _, frame = _case(seed=1, scenes=12)
    out = protocol_intervals(card, frame, resamples=300, seed=0)
    assert out["scenes"] == 12 and set(out["groups"]) == {"all", *(f"command={c}" for c in COMMANDS)}
    for key, fig in out["groups"]["all"].items():
        if key == "samples":
            continue
        assert all(lo <= m <= hi for lo, m, hi in zip(fig["lo"], fig["mean"], fig["hi"])), key
    ev = out["groups"]["all"]["obj_box_col"]["events"]
    assert ev["at_t"] == [int(flags["obj_box_col"][:, k - 1].sum()) for k in (2, 4, 6)]
    assert ev["samples"] == len(frame)
    assert sum(out["groups"][f"command={c}"]["samples"] for c in COMMANDS) == len(frame)


def test_paired_difference_of_a_run_with_itself_is_zero_and_a_shift_is_distinguishable():
    card = get_protocol("uniad")
    _, _, _, frame = _case(seed=2, scenes=10)
    same = paired_intervals(card, frame, frame, resamples=200)
    assert all(v == 0.0 for v in same["figures"]["L2"]["lo"] + same["figures"]["L2"]["hi"])
    assert not any(same["figures"]["L2"]["distinguishable"])
    shifted = frame.copy()
    for j in range(1, 7):
        shifted[f"L2_{j}"] = shifted[f"L2_{j}"] + 0.25
    d = paired_intervals(card, shifted, frame, resamples=200)["figures"]["L2"]
    np.testing.assert_allclose(d["mean"], 0.25) and np.testing.assert_allclose(d["lo"] + d["hi"], 0.25)
    assert all(d["distinguishable"])


def test_event_counts_are_recorded_with_the_bootstrap_off_and_read_as_counts():
    card = get_protocol("stp3")
    _, flags, _, frame = _case(seed=4, scenes=6)
    events = planning_events(card, frame)
    assert set(events) == {k for k in REPORT_KEYS if k in flags}
    for key, ev in events.items():
        assert ev["at_t"] == [int(flags[key][:, k - 1].sum()) for k in card.report_steps]
        assert ev["any_up_to_t"] == [int(flags[key][:, :k].any(1).sum()) for k in card.report_steps]
    n, hits = len(frame), events["obj_box_col"]["at_t"][2]
    assert f"[obj_box_col]: {events['obj_box_col']['at_t'][0]} of {n} samples at 1 s" in format_events(events)
    assert f"{hits} of {n} at 3 s" in format_events(events)


def test_score_with_bootstrap_0_keeps_the_event_counts(infos, tmp_path):
    from ddeval.config import load_config
    from ddeval.engine.test import run_test
    from ddeval.eval.score import score
    from engine_utils import CONST_VEL

    pred = str(tmp_path / "p.json")
    run_test(load_config(CONST_VEL, [f"data.infos_dir={infos}"]), pred, device="cpu", progress=False)
    off, on = (score(pred, infos, ["sparsedrive"], bootstrap=n) for n in (0, 50))
    assert off["bootstrap"] == {"method": "off", "resamples": 0} and "intervals" not in off["planning"]["sparsedrive"]
    ev = off["planning"]["sparsedrive"]["events"]
    assert ev == on["planning"]["sparsedrive"]["events"]
    assert ev["obj_box_col"] == on["planning"]["sparsedrive"]["intervals"]["groups"]["all"]["obj_box_col"]["events"]
    assert "collision events" in off["tables"]["sparsedrive"]


def test_paired_labels_name_the_checkpoints_of_one_run_and_zero_is_unsigned():
    a = {"model": "ego_mlp", "meta": {"checkpoint": "/w/iter_0000500.pt"}}
    b = {"model": "ego_mlp", "meta": {"checkpoint": "/w/iter_0002000.pt"}}
    assert run_labels(a, b, "A", "B") == ("ego_mlp (iter_0000500.pt)", "ego_mlp (iter_0002000.pt)")
    assert run_labels(a, a, "A/m.json", "B/m.json") == ("ego_mlp (A/m.json)", "ego_mlp (B/m.json)")
    assert run_labels({"model": "cv"}, b, "A", "B") == ("cv", "ego_mlp")
    assert _signed(-1e-17, 3) == "+0.000" and _signed(-0.0726, 3) == "-0.073" and _signed(0.5, 1) == "+0.5"


def test_few_scenes_are_flagged_in_the_interval_headers():
    from ddeval.eval.bootstrap import FEW_SCENES, few_scenes_note

    assert few_scenes_note(FEW_SCENES) == "" and few_scenes_note(150) == ""
    assert "only 2 scene(s)" in few_scenes_note(2) and "docs/scoring.md" in few_scenes_note(FEW_SCENES - 1)
