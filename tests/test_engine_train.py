"""`ddeval train`: NaN guard, work-dir rules, checkpoint contents, exact resume after SIGKILL, 2 processes == 1
(DistributedDataParallel: also with a parameter that gets no gradient on some steps, and a NaN on one rank only)."""
from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import dataclass

import pytest
import torch
from ddeval_plugins.baselines.planners import EgoMLP
from engine_utils import (EGO_MLP, GT_ORACLE, final_weights, kill_mid_run, model_config_file,
                          run, run_ranks, torch_threads)

from ddeval.config import ConfigError, load_config
from ddeval.engine import checkpoint as ck
from ddeval.engine.train_log import read_jsonl
from ddeval.engine.train import NonFiniteLossError, train
from ddeval.errors import InputError


def _experiment(infos_dir, **train_changes):
    exp = load_config(EGO_MLP, [f"data.infos_dir={infos_dir}", "model.hidden=32", "data.batch_size=8"])
    return dataclasses.replace(exp, train=dataclasses.replace(exp.train, **train_changes))


class _Flaky(EgoMLP):
    """An ego MLP whose loss is nan on chosen calls (counted from 1)."""

    def __init__(self, bad):
        super().__init__(hidden=32, layers=2)
        self.bad, self.calls = set(bad), 0

    def loss(self, batch):
        self.calls += 1
        out = super().loss(batch)
        if self.calls in self.bad:
            out["loss_plan_l1"] = out["loss_plan_l1"] * float("nan")
        return out


@dataclass(frozen=True)
class _FlakyConfig:
    bad: tuple = ()

    def build(self):
        return _Flaky(self.bad)


def test_nonfinite_steps_are_skipped_logged_then_stop(infos, tmp_path):
    exp = dataclasses.replace(_experiment(infos, iterations=12, checkpoint_interval=4, log_interval=1,
                                          max_nonfinite_steps=3), model=_FlakyConfig(bad=(2, 3, 6, 7, 8)))
    with torch_threads(1), pytest.raises(NonFiniteLossError, match="3 steps in a row.*iteration 8") as err:
        train(exp, str(tmp_path / "w"), progress=False)
    assert "last good checkpoint" in str(err.value) and "iter_0000004.pt" in str(err.value)
    records = read_jsonl(str(tmp_path / "w" / "log.jsonl"))
    assert [r["iter"] for r in records if r["event"] == "nonfinite"] == [2, 3, 6, 7, 8]
    assert [r["streak"] for r in records if r["event"] == "nonfinite"] == [1, 2, 1, 2, 3]
    assert [r["iter"] for r in records if r["event"] == "train"] == [1, 4, 5]  # skipped steps log no train record


def test_a_skipped_step_leaves_the_weights_alone(infos, tmp_path):
    exp = dataclasses.replace(_experiment(infos, iterations=2, checkpoint_interval=1, log_interval=1),
                              model=_FlakyConfig(bad=(2,)))
    with torch_threads(1):
        train(exp, str(tmp_path / "w"), progress=False)
    w1, w2 = final_weights(str(tmp_path / "w"), 1), final_weights(str(tmp_path / "w"), 2)
    assert all(torch.equal(w1[k], w2[k]) for k in w1)


def test_work_dir_rules_and_checkpoint_contents(infos, tmp_path):
    wd = str(tmp_path / "w")
    exp = _experiment(infos, iterations=3, checkpoint_interval=2)
    with torch_threads(1):
        result = train(exp, wd, progress=False)
        assert sorted(os.listdir(wd)) == ["config.json", "iter_0000002.pt", "iter_0000003.pt", "latest.json",
                                          "log.jsonl"]
        with pytest.raises(InputError, match="not empty; pass --resume"):
            train(exp, wd, progress=False)
        train(dataclasses.replace(exp, train=dataclasses.replace(exp.train, iterations=1)), wd, overwrite=True,
              progress=False)
    assert sorted(os.listdir(wd)) == ["config.json", "iter_0000001.pt", "latest.json", "log.jsonl"]
    assert result.iterations == 3 and result.checkpoint.endswith("iter_0000003.pt")
    obj = torch.load(os.path.join(wd, "iter_0000001.pt"), weights_only=True)
    assert obj["format"] == ck.FORMAT and obj["iteration"] == 1 and obj["world_size"] == 1
    assert set(obj) >= {"model", "optimizer", "scheduler", "scaler", "rng", "sampler", "config", "anchors"}
    assert set(obj["rng"][0]) == {"python", "numpy", "torch", "cuda"}
    assert obj["sampler"]["step"] == 1 and obj["scheduler"]["last_iter"] == 0
    saved = json.loads(obj["config"])
    assert saved["model"]["hidden"] == 32 and saved["train"]["iterations"] == 1
    with open(os.path.join(wd, "config.json")) as f:
        assert json.load(f) == saved


def test_resume_refuses_a_changed_config(infos, tmp_path):
    wd = str(tmp_path / "w")
    with torch_threads(1):
        train(_experiment(infos, iterations=2, checkpoint_interval=1), wd, progress=False)
        with pytest.raises(ConfigError, match="train.lr: 0.001 -> 0.5"):
            train(_experiment(infos, iterations=3, lr=0.5), wd, resume=True, progress=False)
    with open(os.path.join(wd, "config.json")) as f:
        assert json.load(f)["train"]["lr"] == 0.001  # the refused run wrote nothing


def test_a_model_without_loss_is_refused(infos, tmp_path):
    exp = load_config(GT_ORACLE, [f"data.infos_dir={infos}"])
    with pytest.raises(ConfigError, match="has nothing to train"):
        train(exp, str(tmp_path / "w"), progress=False)


def _sigkill_sets(infos, iterations):
    return (f"data.infos_dir={infos}", f"train.iterations={iterations}", "train.checkpoint_interval=12",
            "train.log_interval=1", "train.deterministic=True", "model.hidden=64")


def _train_args(infos, wd, iterations, extra=()):
    return ["train", EGO_MLP, "--work-dir", wd, *[a for s in _sigkill_sets(infos, iterations) for a in ("--set", s)],
            "--device", "cpu", *extra]


def test_resume_after_sigkill_is_bit_identical(infos, tmp_path):
    total = 80
    ref, cut = str(tmp_path / "ref"), str(tmp_path / "cut")
    killed_at = kill_mid_run(_train_args(infos, cut, total), cut, at_least=30,  # checkpoints every 12
                             beside=lambda: _one_process(EGO_MLP, ref, _sigkill_sets(infos, total)))
    saved_at = torch.load(ck.WorkDir(cut).latest(), weights_only=True)["iteration"]
    assert saved_at <= killed_at < total  # iterations past the last checkpoint are lost and are redone
    run(_train_args(infos, cut, total, ["--resume"]))
    a, b = final_weights(ref), final_weights(cut)
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    def curve(wd):
        return [(r["iter"], r["loss"]) for r in read_jsonl(os.path.join(wd, "log.jsonl"), "train")]

    assert curve(cut) == curve(ref)  # the resumed log reads like the uninterrupted one
    assert len(read_jsonl(os.path.join(cut, "log.jsonl"), "resume")) == 1


def _one_process(config: str, work_dir: str, sets: tuple = ()) -> None:
    """The 1-process reference of a 2-process test, in this process (one thread, as the subprocesses run)."""
    with torch_threads(1):
        train(load_config(config, list(sets)), work_dir, device="cpu", progress=False)


def _optimizer_steps(work_dir, iteration, name):
    """AdamW's step count of parameter ``name`` in the checkpoint of ``iteration`` (0 when it has no state)."""
    obj = torch.load(ck.WorkDir(work_dir).checkpoint(iteration), weights_only=True)["optimizer"]
    ids = {n: i for g in obj["param_groups"] for n, i in zip(g["param_names"], g["params"])}
    return int(obj["state"].get(ids[name], {}).get("step", 0))


def _records(wd, event, key):
    return [r[key] for r in read_jsonl(os.path.join(wd, "log.jsonl"), event)]


def test_a_parameter_without_gradient_trains_the_same_on_two_processes(infos, tmp_path):
    """`extra` is used on even iterations only. Under DDP (find_unused_parameters) it keeps grad None on the odd
    ones on both processes, so AdamW gives it no update there (no momentum step, no weight decay), exactly as one
    process does; before DDP the hand-made average filled in zeros and decayed it on 2 processes only. Also the
    suite's test that 2 processes train as 1 (losses, gradient norms and weights, with a warm-up): the rest of the
    model is an ego MLP on `train_valid` (every waypoint valid, so a per-rank mean of the L1 loss equals the global
    mean)."""
    cfg = model_config_file(str(tmp_path), infos, "BranchSkipConfig()", find_unused_parameters=True, warmup_iters=2)
    one, two = str(tmp_path / "one"), str(tmp_path / "two")
    _one_process(cfg, one)
    run_ranks(["train", cfg, "--work-dir", two, "--device", "cpu"])
    for wd in (one, two):
        steps = [_optimizer_steps(wd, it, "extra.weight") for it in range(1, 7)]
        assert steps == [0, 1, 1, 2, 2, 3]  # updated on iterations 2, 4, 6 only
        assert [_optimizer_steps(wd, it, "mlp.0.weight") for it in range(1, 7)] == [1, 2, 3, 4, 5, 6]
        w2, w3 = final_weights(wd, 2)["extra.weight"], final_weights(wd, 3)["extra.weight"]
        assert torch.equal(w2, w3)  # iteration 3 skipped the branch: not even weight decay moved it
    assert _records(two, "train", "loss") == pytest.approx(_records(one, "train", "loss"), rel=1e-5, abs=1e-6)
    assert _records(two, "train", "grad_norm") == pytest.approx(_records(one, "train", "grad_norm"), rel=1e-5)
    a, b = final_weights(one), final_weights(two)
    assert a.keys() == b.keys() and all(torch.allclose(a[k], b[k], rtol=1e-4, atol=1e-6) for k in a)
    assert torch.load(ck.WorkDir(two).latest(), weights_only=True)["world_size"] == 2


def test_a_parameter_without_gradient_needs_find_unused_parameters(infos, tmp_path):
    cfg = model_config_file(str(tmp_path), infos, "BranchSkipConfig()", iterations=3)
    proc = run_ranks(["train", cfg, "--work-dir", str(tmp_path / "w"), "--device", "cpu"], check=False)
    assert proc.returncode != 0 and "--set train.find_unused_parameters=True" in proc.stdout + proc.stderr


def test_a_nan_on_one_rank_skips_the_step_on_every_rank(infos, tmp_path):
    """A nan loss on rank 1 only (iteration 2): both processes skip the step (no backward, no update), and the
    run then goes on as one process whose own loss was nan at iteration 2."""
    one_dir, two_dir = tmp_path / "one", tmp_path / "two"
    one_dir.mkdir()
    two_dir.mkdir()
    cfg1 = model_config_file(str(one_dir), infos, "RankNaNConfig(bad=(2,), rank=0)", iterations=4)
    cfg2 = model_config_file(str(two_dir), infos, "RankNaNConfig(bad=(2,), rank=1)", iterations=4)
    one, two = str(one_dir / "w"), str(two_dir / "w")
    _one_process(cfg1, one)
    run_ranks(["train", cfg2, "--work-dir", two, "--device", "cpu"])
    for wd in (one, two):
        assert _records(wd, "nonfinite", "iter") == [2] and _records(wd, "train", "iter") == [1, 3, 4]
        w1, w2 = final_weights(wd, 1), final_weights(wd, 2)
        assert all(torch.equal(w1[k], w2[k]) for k in w1)
    assert _records(two, "train", "loss") == pytest.approx(_records(one, "train", "loss"), rel=1e-5, abs=1e-6)
    a, b = final_weights(one), final_weights(two)
    assert all(torch.allclose(a[k], b[k], rtol=1e-4, atol=1e-6) for k in a)


def test_amp_on_the_cpu_says_it_trains_in_float32(infos, tmp_path, caplog):
    exp = _experiment(infos, iterations=1, amp=True, checkpoint_interval=1)
    with torch_threads(1), caplog.at_level("INFO", logger="ddeval"):
        train(exp, str(tmp_path / "w"), device="cpu", progress=False)
    said = [r for r in caplog.records if "train.amp=True has no effect on cpu" in r.getMessage()]
    assert len(said) == 1 and said[0].levelname == "INFO" and "float32" in said[0].getMessage()
