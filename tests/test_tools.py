"""tools/: the SparseDrive-style entry points, each run once for real on the tiny synthetic dataset (create_data, the
four k-means kinds, train + test + score + compare of a tiny ego-MLP, cache_features of the tiny stage-2 model, as
`python tools/X.py` runs them but in this process; dist_train.sh and dist_test.sh on 2 CPU processes under torchrun),
and the --help of each."""
from __future__ import annotations

import contextlib
import io
import json
import os
import pickle
import runpy
import shutil
import subprocess
import sys

import numpy as np
import pytest

from ddeval.vocab import DETECTION_CLASSES

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
EGO_MLP = os.path.join(ROOT, "configs", "baselines", "ego_mlp.py")
PY_TOOLS = ("train.py", "test.py", "create_data.py", "score.py", "compare.py", "visualize.py", "kmeans/kmeans_plan.py",
            "kmeans/kmeans_motion.py", "kmeans/kmeans_det.py", "kmeans/kmeans_map.py", "cache_features.py",
            "convert_checkpoint.py", "benchmark.py")


def _run(*cmd: str, check: bool = True, timeout: float = 120) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHON=sys.executable)
    proc = subprocess.run(list(cmd), cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
    if check and proc.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} -> {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return proc


def _tool(name: str, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    """`python tools/NAME ARGS`, run as that command runs it (as __main__, with its folder first on sys.path and
    ARGS in sys.argv) but in this process: each tool is a thin wrapper of `ddeval`, and one torch import serves them
    all. Returns its exit code and what it printed."""
    path = os.path.join(ROOT, "tools", name)
    saved_argv, saved_path = sys.argv, list(sys.path)
    out, err, code = io.StringIO(), io.StringIO(), 0
    sys.argv, sys.path = [path, *args], [os.path.dirname(path), *sys.path]
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            runpy.run_path(path, run_name="__main__")
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        sys.argv, sys.path = saved_argv, saved_path
    proc = subprocess.CompletedProcess([path, *args], code, out.getvalue(), err.getvalue())
    if check and code != 0:
        raise AssertionError(f"tools/{name} {' '.join(args)} -> {code}\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return proc


@pytest.fixture(scope="module")
def infos(tiny_root, tmp_path_factory) -> str:
    """tools/create_data.py in mmdet3d's spelling on the tiny dataroot."""
    out = str(tmp_path_factory.mktemp("tools") / "infos")
    proc = _tool("create_data.py", "nuscenes", "--root-path", tiny_root, "--out-dir", out, "--version", "v1.0-mini",
                 "--extra-tag", "nuscenes", "--workers", "1", "--quiet")
    assert [line.split() for line in proc.stdout.splitlines()[1:3]] == [["train", "10", "samples,", "1", "scenes"],
                                                                        ["val", "10", "samples,", "1", "scenes"]]
    assert json.load(open(os.path.join(out, "gt_cache", "index.json")))["source"]["dataset"] == "ddeval-synthetic"
    return out


def _anchor_infos(infos: str, path: str) -> str:
    """train + val infos with every future complete, commands cycling right / left / straight and names cycling
    over the detection classes: tiny's 10-keyframe scenes have no 6 s agent future and no turn, and k-means refuses
    an empty group."""
    recs = [i for s in ("train", "val") for i in pickle.load(open(os.path.join(infos, f"{s}.pkl"), "rb"))["infos"]]
    for k, info in enumerate(recs):
        n = len(info["gt_boxes"])
        info["gt_ego_fut_masks"] = np.ones(6, dtype=np.float32)
        info["gt_ego_fut_cmd"] = np.eye(3, dtype=np.float32)[k % 3]
        info["gt_agent_fut_masks"] = np.ones((n, 12), dtype=np.float32)
        info["gt_names"] = np.array([DETECTION_CLASSES[(k + j) % 10] for j in range(n)])
        info["gt_boxes"][:, :2] *= 0.1  # all within SparseDrive's 55 m range
    with open(path, "wb") as f:
        pickle.dump({"infos": recs, "metadata": {"version": "v1.0-mini"}}, f)
    return path


def test_kmeans_tools_write_sparsedrive_npy_files(infos, tmp_path):
    src = _anchor_infos(infos, str(tmp_path / "anchor_infos.pkl"))
    out = str(tmp_path / "kmeans")
    shapes = {"plan": ("1", (3, 1, 6, 2)), "motion": ("2", (10, 2, 12, 2)), "det": ("10", (10, 11)),
              "map": ("4", (4, 20, 2))}
    for kind, (k, shape) in shapes.items():
        _tool(f"kmeans/kmeans_{kind}.py", "--ann-file", src, "--out", out, "--k", k, "--n-init", "1", "--no-plot")
        assert np.load(os.path.join(out, f"kmeans_{kind}_{k}.npy")).shape == shape
        assert os.path.isfile(os.path.join(out, f"kmeans_{kind}_{k}.npz"))
    # the CLI's status comes back: tiny's own train split has no turn, so 1 plan anchor per command is refused
    bad = _tool("kmeans/kmeans_plan.py", "--infos", os.path.join(infos, "train.pkl"), "--out", out + "2", "--k", "1",
                check=False)
    assert bad.returncode == 2 and "command 'right': 0 samples" in bad.stderr


def _train_args(infos: str, iterations: int = 2) -> list:
    return ["--cfg-options", f"data.infos_dir={infos}", f"train.iterations={iterations}",
            f"train.checkpoint_interval={iterations}", "train.warmup_iters=0", "train.log_interval=1",
            "model.hidden=16", "data.batch_size=4", "--device", "cpu"]


def test_train_test_score_compare(infos, tmp_path):
    work = str(tmp_path / "work")
    _tool("train.py", EGO_MLP, "--work-dir", work, "--seed", "3", *_train_args(infos), "--quiet")
    assert os.path.isfile(os.path.join(work, "iter_0000002.pt"))
    assert json.load(open(os.path.join(work, "config.json")))["train"]["seed"] == 3
    pred = str(tmp_path / "pred.json")
    proc = _tool("test.py", EGO_MLP, work, "--out", pred, "--data", infos, "--eval", "bbox", "--device", "cpu",
                 "--cfg-options", "model.hidden=16")
    assert "protocol sparsedrive" in proc.stdout  # --eval: scored by `ddeval score`
    assert len(json.load(open(pred))["results"]) == 10
    score = str(tmp_path / "score")
    _tool("score.py", "--pred", pred, "--gt", infos, "--protocol", "sparsedrive", "--out", score)
    data = json.load(open(os.path.join(score, "metrics.json")))["data"]
    assert (data["dataset"], data["synthetic_seed"], data["samples"]) == ("ddeval-synthetic", 0, 10)
    text = _tool("compare.py", os.path.join(score, "metrics.json"), "--published", "--protocol", "sparsedrive").stdout
    assert text.startswith("Rows on different data") and "| ego_mlp | B |" in text
    missing = _tool("test.py", EGO_MLP, work, "--out", pred, "--eval", check=False)
    assert missing.returncode == 2 and "--eval scores against a GT cache" in missing.stderr


def test_cache_features_writes_the_split_cache(infos, tmp_path):
    """tools/cache_features.py with the tiny stage-2 config's fresh perception as the stage-1 file (a state dict)."""
    import torch

    from ddeval.config import load_config

    small = ["data.input_size=(176,64)", "model.ego_feature_map_scale=(2,6)"]
    model = load_config(os.path.join(ROOT, "configs", "tiny_stage2.py"), small).model.build()
    stage1 = str(tmp_path / "stage1.pt")
    torch.save({k: v for k, v in model.state_dict().items() if not k.startswith("motion_plan_head.")}, stage1)
    out = str(tmp_path / "features")
    proc = _tool("cache_features.py", os.path.join(ROOT, "configs", "tiny_stage2.py"), stage1, "--out", out,
                 "--data", infos, "--split", "val", "--device", "cpu", "--quiet", "--cfg-options", *small)
    assert "wrote the feature cache of 10 samples (val split)" in proc.stdout
    manifest = json.load(open(os.path.join(out, "val", "manifest.json")))
    assert manifest["num_samples"] == 10 and manifest["checkpoint"]["path"] == stage1


@pytest.mark.skipif(shutil.which("torchrun", path=os.path.dirname(sys.executable)) is None,
                    reason="torchrun is not installed next to this python")
def test_dist_train_runs_two_processes_under_torchrun(infos, tmp_path):
    """The suite's one run of the real torchrun: launcher and 2 fresh interpreters of tools/train.py (gloo)."""
    work = str(tmp_path / "dist")
    _run("bash", os.path.join(ROOT, "tools", "dist_train.sh"), EGO_MLP, "2", "--work-dir", work, *_train_args(infos),
         "--quiet", timeout=180)
    assert os.path.isfile(os.path.join(work, "iter_0000002.pt"))
    import torch

    assert torch.load(os.path.join(work, "iter_0000002.pt"), weights_only=True)["world_size"] == 2


def test_dist_test_hands_its_arguments_to_torchrun(tmp_path):
    """dist_test.sh's command line, read from a stand-in interpreter (PYTHON). The pieces it joins run for real
    elsewhere: torchrun starting 2 tools/*.py processes (the dist_train.sh test above), tools/test.py
    (test_train_test_score_compare) and 2 processes of `ddeval test` writing what 1 writes
    (test_engine_test.py::test_two_processes_write_the_same_predictions)."""
    argv_file = tmp_path / "argv.txt"
    stand_in = tmp_path / "python"
    stand_in.write_text(f'#!/usr/bin/env bash\nprintf "%s\\n" "$@" > {str(argv_file)!r}\n')
    stand_in.chmod(0o755)
    script = os.path.join(ROOT, "tools", "dist_test.sh")
    env = dict(os.environ, PYTHON=str(stand_in))
    done = subprocess.run(["bash", script, EGO_MLP, "work", "2", "--out", "p.json", "--data", "infos"], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert argv_file.read_text().splitlines() == [
        "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", os.path.join(ROOT, "tools", "test.py"),
        EGO_MLP, "work", "--out", "p.json", "--data", "infos"]
    done = subprocess.run(["bash", script, EGO_MLP, "work", "2"], cwd=ROOT, env=dict(env, PORT="29533"),
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0 and argv_file.read_text().splitlines()[2] == "--master_port=29533"
    refused = _run("bash", script, EGO_MLP, "work", "2", "--eval", check=False)
    assert refused.returncode == 2 and "--eval" in refused.stderr


def test_visualize_writes_both_pictures(tiny_root, tmp_path):
    out = str(tmp_path / "viz")
    proc = _tool("visualize.py", "--dataroot", tiny_root, "--scene", "scene-0103", "--sample-index", "3", "--out", out)
    assert proc.stdout.split() == [os.path.join(out, "cameras.png"), os.path.join(out, "bev.png")]
    assert all(open(p, "rb").read(8) == b"\x89PNG\r\n\x1a\n" for p in proc.stdout.split())
    bad = _tool("visualize.py", "--dataroot", tiny_root, "--scene", "scene-9999", "--out", out, check=False)
    assert bad.returncode == 2 and "--scene scene-9999" in bad.stderr and "['scene-0061', 'scene-0103']" in bad.stderr


def test_every_tool_has_help():
    found = {}
    for name in PY_TOOLS:
        proc = _tool(name, "--help", check=False)
        found[name] = (proc.returncode, proc.stdout.startswith("usage:"))
    assert found == {name: (0, True) for name in PY_TOOLS}
    usage = _run("bash", os.path.join(ROOT, "tools", "dist_train.sh"), "--help").stdout
    assert usage.startswith("usage: bash tools/dist_train.sh CONFIG NPROC")
    assert _run("bash", os.path.join(ROOT, "tools", "dist_train.sh"), check=False).returncode == 2
