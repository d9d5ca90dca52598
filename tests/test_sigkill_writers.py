"""SIGKILL in the middle of each long-running writer leaves nothing that a later command accepts as complete."""
from __future__ import annotations

import glob
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, List

from engine_utils import CONST_VEL, EGO_MLP, ROOT, env

from ddeval.cli import main
from ddeval.engine import checkpoint as ck

#: Runs the CLI with one writer step held open: when the file or folder named by DDEVAL_HOLD_TARGET (a suffix) is
#: fully written but not yet renamed into place, it touches DDEVAL_HOLD_MARK and sleeps, so the test can kill it at
#: the worst moment instead of racing a millisecond window.
HOLD = """
import os, sys, time
import ddeval.fileio as fileio
target, mark = os.environ["DDEVAL_HOLD_TARGET"], os.environ["DDEVAL_HOLD_MARK"]
def hold():
    open(mark, "w").close()
    time.sleep(120)
write_file, publish = fileio.atomic_write, fileio.publish_folder
def atomic_write(path, write, overwrite=False):
    def held(f):
        write(f)
        f.flush()
        if str(path).endswith(target):
            hold()
    return write_file(path, held, overwrite)
def publish_folder(stage, out, last=(), prune=()):
    if str(out).endswith(target):
        hold()
    return publish(stage, out, last, prune)
fileio.atomic_write, fileio.publish_folder = atomic_write, publish_folder
if target.endswith(".pt"):  # checkpoints: atomic_torch_save holds its own reference
    import ddeval.engine.checkpoint as ck
    ck.atomic_write = atomic_write
from ddeval.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _kill_when(cmd: List[str], ready: Callable[[], bool], extra_env: dict = None, timeout: float = 120) -> None:
    """Start ``cmd`` in its own process group and SIGKILL the group as soon as ``ready()``; it must not end first."""
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env(**(extra_env or {})), stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, start_new_session=True)
    deadline = time.time() + timeout
    try:
        while time.time() < deadline and proc.poll() is None and not ready():
            time.sleep(0.005)
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    finally:
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL, f"ended before the kill ({proc.returncode}): {err[-2000:]}"


def _held(tmp_path: Path, target: str, *args: str):
    """(command, environment, ready) of a CLI run held just before ``target`` is renamed into place."""
    mark = tmp_path / "held.mark"
    cmd = [sys.executable, "-c", HOLD, "--quiet", *args]
    return cmd, {"DDEVAL_HOLD_TARGET": target, "DDEVAL_HOLD_MARK": str(mark)}, mark.exists


def _cli(*args: str) -> int:
    try:
        return main(["--quiet", *args])
    except SystemExit as exc:
        return int(exc.code)


def test_make_synthetic_killed_mid_render_leaves_no_dataroot(tmp_path, capsys):
    out = tmp_path / "synthetic"
    cmd = [sys.executable, "-m", "ddeval", "--quiet", "make-synthetic", "--preset", "tiny", "--image-size", "160",
           "90", "--workers", "1", "--out", str(out)]
    _kill_when(cmd, lambda: bool(glob.glob(f"{out}.partial-*/samples/CAM_FRONT/*.jpg")))
    assert not out.exists()
    partial = glob.glob(f"{out}.partial-*")
    assert len(partial) == 1
    for root in (str(out), partial[0]):  # neither the output nor the leftover is a dataroot create-data accepts
        assert _cli("create-data", "--dataroot", root, "--version", "v1.0-mini", "--out", str(tmp_path / "i")) == 2
        assert "ddeval create-data: error:" in capsys.readouterr().err
    assert not (tmp_path / "i").exists()


def test_create_data_killed_before_publishing_leaves_nothing(tiny_root, tmp_path, capsys):
    out = tmp_path / "infos"
    cmd, extra, ready = _held(tmp_path, "infos", "create-data", "--dataroot", tiny_root, "--version", "v1.0-mini",
                              "--workers", "1", "--out", str(out))
    _kill_when(cmd, ready, extra)
    stage = glob.glob(str(tmp_path / ".infos.create-data-tmp-*"))
    assert len(stage) == 1 and os.path.isfile(os.path.join(stage[0], "gt_cache", "index.json"))  # all written
    assert not out.exists()  # ... and none of it published
    assert _cli("score", "--pred", str(tmp_path / "p.json"), "--gt", str(out)) == 2
    assert _cli("kmeans", "--infos", str(out / "train.pkl"), "--out", str(tmp_path / "a")) == 2
    capsys.readouterr()
    assert _cli("create-data", "--dataroot", tiny_root, "--version", "v1.0-mini", "--workers", "1",
                "--out", str(out)) == 0  # the re-run is not blocked by the leftover
    assert sorted(os.listdir(out)) == ["gt_cache", "train.pkl", "val.pkl"]


def test_test_killed_before_renaming_leaves_no_predictions(infos, tmp_path, capsys):
    out = tmp_path / "pred.json"
    cmd, extra, ready = _held(tmp_path, "pred.json", "test", CONST_VEL, "--data", infos, "--out", str(out),
                              "--device", "cpu")
    _kill_when(cmd, ready, extra)
    assert not out.exists()
    (tmp_file,) = glob.glob(str(tmp_path / ".pred.json.*.tmp"))
    assert os.path.getsize(tmp_file) > 0  # the content was there, under a name no command reads
    assert _cli("score", "--pred", str(out), "--gt", infos) == 2
    assert "no such file" in capsys.readouterr().err


def test_score_killed_before_publishing_leaves_no_metrics(infos, tmp_path, capsys):
    pred = tmp_path / "pred.json"
    assert _cli("test", CONST_VEL, "--data", infos, "--out", str(pred), "--device", "cpu") == 0
    out = tmp_path / "scored"
    cmd, extra, ready = _held(tmp_path, "scored", "score", "--pred", str(pred), "--gt", infos, "--out", str(out),
                              "--protocol", "vad")
    _kill_when(cmd, ready, extra)
    (stage,) = glob.glob(str(tmp_path / ".scored.score-tmp-*"))
    assert sorted(os.listdir(stage)) == ["metrics.json", "per_sample_vad.csv"]
    assert not out.exists()
    capsys.readouterr()
    assert _cli("compare", str(out / "metrics.json")) == 2
    assert "metrics.json" in capsys.readouterr().err
    assert _cli("score", "--pred", str(pred), "--gt", infos, "--out", str(out), "--protocol", "vad") == 0
    assert sorted(os.listdir(out)) == ["metrics.json", "per_sample_vad.csv"]


def test_train_killed_while_writing_a_checkpoint_resumes_from_a_complete_one(infos, tmp_path):
    wd = tmp_path / "work"
    args = ["train", EGO_MLP, "--work-dir", str(wd), "--device", "cpu", "--set", f"data.infos_dir={infos}",
            "--set", "model.hidden=16", "--set", "train.iterations=20", "--set", "train.checkpoint_interval=10"]
    work = ck.WorkDir(str(wd))
    last = os.path.basename(work.checkpoint(20))
    cmd, extra, ready = _held(tmp_path, last, *args)  # held while the second checkpoint is written
    _kill_when(cmd, ready, extra)
    assert [i for i, _ in work.checkpoints()] == [10]  # the written but unrenamed last one is not a checkpoint
    assert glob.glob(str(wd / f".{last}.*.tmp"))
    assert ck.load_checkpoint(work.latest())["iteration"] == 10
    assert _cli("train", *args[1:], "--resume") == 0
    assert ck.load_checkpoint(work.latest())["iteration"] == 20
