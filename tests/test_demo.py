"""`ddeval demo` end to end on the tiny synthetic dataset: infos, anchors, three baselines, DiffusionDrive on the
GT-perception track, scores, tables, pictures."""
from __future__ import annotations

import json
import os
import shutil

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_demo_runs_the_whole_evaluation_path(tiny_root, tmp_path, capsys):
    from ddeval.demo import run_demo

    configs = tmp_path / "configs"
    configs.mkdir()
    for name in ("constant_velocity", "gt_oracle"):
        shutil.copy(os.path.join(ROOT, "configs", "baselines", f"{name}.py"), configs)
    (configs / "ego_mlp.py").write_text(
        "import dataclasses, runpy\n"
        f"base = runpy.run_path({os.path.join(ROOT, 'configs', 'baselines', 'ego_mlp.py')!r})['config']\n"
        "config = dataclasses.replace(base, train=dataclasses.replace(base.train, iterations=20,\n"
        "                             checkpoint_interval=10, warmup_iters=2))\n")
    out = tmp_path / "demo"
    # (tiny has too few turning samples for 6 plan anchors per command: the k-means step is tested elsewhere)
    planner = dict(planner_iterations=2, planner_configs=os.path.join(ROOT, "configs", "gt_track"))
    assert run_demo(tiny_root, "tiny", str(out), 0, 1, progress=False, configs=str(configs), anchors=False,
                    **planner) == 0
    tables = (out / "tables.md").read_text()
    for name in ("constant_velocity", "gt_oracle", "ego_mlp", "diffusiondrive_ego", "protocol `sparsedrive`",
                 "protocol `vad`"):
        assert name in tables
    assert tables.count("[A] ddeval-synthetic (seed 0, preset tiny) v1.0-mini val, 10 samples (3 rows); [B] "
                        "ddeval-synthetic (seed 0, preset tiny) v1.0-mini val, 10 samples, perception: ground truth "
                        "(clean) (1 row).") == 2
    planner_row = next(line for line in tables.splitlines() if line.startswith("| diffusiondrive_ego"))
    assert planner_row.split("|")[2].strip() == "B"  # GT perception: another data group, never ranked with [A]
    oracle = next(line for line in tables.splitlines() if line.startswith("| gt_oracle"))
    assert oracle.split("|")[2].strip() == "A"  # all rows on the same data
    assert oracle.split("|")[3].strip() == "**0.00**"  # the oracle's L2 at 1 s (the best: bold)
    for name in ("constant_velocity", "gt_oracle", "ego_mlp"):
        assert (out / "baselines" / name / "score" / "metrics.json").is_file()
    meta = json.loads((out / "diffusiondrive_ego" / "predictions.json").read_text())["meta"]
    assert meta["inputs"]["perception"] == "ground_truth" and meta["checkpoint_iteration"] == 2
    assert (out / "bev.png").is_file()
    for name in ("best", "worst"):  # DiffusionDrive's 3 best and 3 worst samples, drawn from its predictions file
        assert len(list((out / "pictures" / name).glob("0?_*_bev.png"))) == 3
    assert len(list((out / "pictures" / "video").glob("scene-0103.*"))) == 1
    printed = capsys.readouterr().out
    assert "$ ddeval create-data" in printed and "$ ddeval train" in printed and "$ ddeval visualize" in printed
    # a second run reuses every finished step
    assert run_demo(tiny_root, "tiny", str(out), 0, 1, progress=False, configs=str(configs), anchors=False,
                    **planner) == 0
    assert "$ ddeval" not in capsys.readouterr().out


def test_demo_recreates_a_cache_of_another_version_and_rescores(tmp_path, monkeypatch):
    """A GT cache of another format version is not current (the demo re-creates it with --overwrite); metrics older
    than the cache are re-scored from the existing predictions, without re-running the model."""
    import json

    from ddeval import demo
    from ddeval.data.gt_cache import FORMAT_VERSION

    index = tmp_path / "infos" / "gt_cache" / "index.json"
    index.parent.mkdir(parents=True)
    assert not demo._cache_is_current(str(index))
    index.write_text(json.dumps({"format_version": FORMAT_VERSION - 1}))
    assert not demo._cache_is_current(str(index))
    index.write_text(json.dumps({"format_version": FORMAT_VERSION}))
    assert demo._cache_is_current(str(index))

    metrics = tmp_path / "baselines" / "gt_oracle" / "score" / "metrics.json"
    metrics.parent.mkdir(parents=True)
    metrics.write_text("{}")
    os.utime(metrics, (1, 1))  # older than the cache
    calls = []
    monkeypatch.setattr(demo, "_ddeval", lambda argv, quiet: calls.append(argv))
    demo._baseline("gt_oracle", "configs", str(tmp_path / "infos"), str(tmp_path), True)
    assert [c[0] for c in calls] == ["score"]
    calls.clear()
    os.utime(metrics, None)  # newer but without the data block that compare ranks by: re-scored
    demo._baseline("gt_oracle", "configs", str(tmp_path / "infos"), str(tmp_path), True)
    assert [c[0] for c in calls] == ["score"]
    calls.clear()
    metrics.write_text(json.dumps({"data": {"dataset": "ddeval-synthetic"}}))  # newer, with its data: nothing to do
    demo._baseline("gt_oracle", "configs", str(tmp_path / "infos"), str(tmp_path), True)
    assert calls == []
