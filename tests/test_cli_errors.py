"""Every command, every bad input: one line naming the file or key, exit status 2, no traceback, nothing written."""
from __future__ import annotations

import hashlib
import json
import os
import pickle
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional, Tuple

import pytest
import torch
from engine_utils import CONST_VEL, EGO_MLP, ROOT

from ddeval.cli import main
from ddeval.data.preflight import LOCATIONS


@dataclass
class Env:
    """Paths a case may use: ``root`` a private dataroot (tables and map expansions copied, the rest linked),
    ``infos`` a private copy of create-data's output, ``pred`` a valid predictions file, ``tmp`` the case's
    folder (outputs go to ``tmp/out*``)."""

    tmp: Path
    root: Path
    infos: Path
    pred: Path

    def fmt(self, text: str) -> str:
        return text.format(tmp=self.tmp, root=self.root, infos=self.infos, pred=self.pred, ego=EGO_MLP,
                           cv=CONST_VEL)


@dataclass
class Case:
    id: str
    argv: str  # split on blanks after formatting with Env's fields
    expect: Tuple[str, ...]  # substrings of the error line (the offending file / key among them)
    setup: Optional[Callable[[Env], None]] = None
    absent: Tuple[str, ...] = ("{tmp}/out",)  # nothing written there
    unchanged: Tuple[str, ...] = ()  # files the user had, byte for byte the same afterwards


# ------------------------------------------------------------------------------------------------ corruptions
def _write(path: Path, text: str) -> None:
    if path.is_symlink():
        path.unlink()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


def _truncate(path: Path, keep: float = 0.5) -> None:
    data = path.read_bytes()
    if path.is_symlink():
        path.unlink()
    path.write_bytes(data[: int(len(data) * keep)])


def _table(name: str) -> Callable[[Env], Path]:
    return lambda env: env.root / "v1.0-mini" / f"{name}.json"


def _edit_table(name: str, edit: Callable[[list], object]) -> Callable[[Env], None]:
    def apply(env: Env) -> None:
        path = _table(name)(env)
        path.write_text(json.dumps(edit(json.loads(path.read_text()))))
    return apply


def _drop_field(records: list, key: str) -> list:
    del records[3][key]
    return records


def _pickle(path: Path, obj: object) -> None:
    with open(path, "wb") as f:
        pickle.dump(obj, f)


def _bare_infos(folder: Path, split: str) -> None:
    """An info pickle whose one record has the identity fields but none of the GT (a test-split pickle)."""
    folder.mkdir()
    _pickle(folder / f"{split}.pkl", {"infos": [{"token": "a", "timestamp": 1, "scene_token": "s"}], "metadata": {}})


def _file(rel: str, text: str = "hello") -> Callable[[Env], None]:
    return lambda env: _write(env.tmp / rel, text)


def _dir(rel: str) -> Callable[[Env], None]:
    return lambda env: (env.tmp / rel).mkdir(parents=True)


def _config(text: str) -> Callable[[Env], None]:
    return lambda env: _write(env.tmp / "cfg.py", text)


def _torch(obj: Callable[[], object]) -> Callable[[Env], None]:
    return lambda env: torch.save(obj(), env.tmp / "ckpt.pt")


def _both(*steps: Callable[[Env], None]) -> Callable[[Env], None]:
    def apply(env: Env) -> None:
        for step in steps:
            step(env)
    return apply


# ------------------------------------------------------------------------------------------------ the cases
CD = "create-data --dataroot {root} --version v1.0-mini --workers 1 --out {tmp}/out"
CREATE_DATA = [
    Case("truncated-table", CD, ("sample.json", "a JSON list of records", "truncated"),
         lambda env: _truncate(_table("sample")(env))),
    Case("object-table", CD, ("scene.json", "a JSON list of records", "a JSON object"),
         lambda env: _write(_table("scene")(env), '{"token": "x"}')),
    Case("empty-table-file", CD, ("log.json", "an empty file"), lambda env: _write(_table("log")(env), "")),
    Case("missing-table", CD, ("missing ['ego_pose.json']",), lambda env: _table("ego_pose")(env).unlink()),
    Case("record-without-field", CD, ("sample.json, record 3", "no ['timestamp']"),
         _edit_table("sample", lambda r: _drop_field(r, "timestamp"))),
    Case("record-not-object", CD, ("instance.json, record 0", "a JSON object", "found list"),
         _edit_table("instance", lambda r: [[1, 2]] + r[1:])),
    Case("no-samples", CD, ("sample.json", "at least one sample", "an empty list"),
         _both(_edit_table("sample", lambda r: []), _edit_table("sample_data", lambda r: []),
               _edit_table("sample_annotation", lambda r: []))),
    Case("map-table-truncated", CD, ("map.json",), lambda env: _truncate(_table("map")(env), 0.9)),
    Case("map-expansion-truncated", CD, (f"{LOCATIONS[0]}.json", "map-expansion"),
         lambda env: _truncate(env.root / "maps" / "expansion" / f"{LOCATIONS[0]}.json", 0.6)),
    Case("map-expansion-missing", CD, ("missing ['singapore-queenstown.json']",),
         lambda env: (env.root / "maps" / "expansion" / "singapore-queenstown.json").unlink()),
    Case("map-png-missing", CD, ("map masks", "missing ['maps/"),
         lambda env: next(p for p in (env.root / "maps").glob("*.png")).unlink()),
    Case("can-bus-missing", CD, ("CAN bus", "can_bus"), lambda env: (env.root / "can_bus").unlink()),
    Case("dataroot-missing", CD.replace("{root}", "{tmp}/nope"), ("--dataroot", "no folder at")),
    Case("dataroot-is-file", CD.replace("{root}", "{tmp}/f"), ("--dataroot", "a file at"), _file("f")),
    Case("version-folder-absent", CD.replace("v1.0-mini", "v1.0-trainval"),
         ("v1.0-trainval", "--version v1.0-mini")),
    Case("out-is-file", CD, ("--out", "a file"), _file("out"), absent=(), unchanged=("{tmp}/out",)),
    Case("out-exists", CD, ("train.pkl already exists", "--overwrite"), _file("out/train.pkl", "mine"),
         absent=("{tmp}/out/val.pkl", "{tmp}/out/gt_cache"), unchanged=("{tmp}/out/train.pkl",)),
    Case("workers-zero", CD.replace("--workers 1", "--workers 0"), ("--workers", "positive integer")),
]

KM = "kmeans --infos {infos}/train.pkl --kind plan --out {tmp}/out --no-plot"
KMEANS = [
    Case("infos-not-pickle", KM.replace("{infos}/train.pkl", "{tmp}/x.pkl"), ("x.pkl", "does not unpickle"),
         _file("x.pkl", "garbage")),
    Case("infos-truncated", KM, ("train.pkl", "does not unpickle"), lambda env: _truncate(env.infos / "train.pkl")),
    Case("infos-directory", KM.replace("{infos}/train.pkl", "{infos}"), ("infos file", "a directory")),
    Case("infos-missing", KM.replace("train.pkl", "nope.pkl"), ("nope.pkl", "no file")),
    Case("infos-wrong-layout", KM.replace("{infos}/train.pkl", "{tmp}/x.pkl"), ("x.pkl", "an 'infos' list"),
         lambda env: _pickle(env.tmp / "x.pkl", [1, 2])),
    Case("infos-without-fields", KM.replace("{infos}/train.pkl", "{tmp}/x.pkl"), ("plan anchors", "fields"),
         lambda env: _pickle(env.tmp / "x.pkl", {"infos": [{"token": "a", "timestamp": 1}], "metadata": {}})),
    Case("n-init-zero", KM + " --n-init 0", ("--n-init", "positive integer")),
    Case("max-iter-negative", KM + " --max-iter -3", ("--max-iter", "positive integer")),
    Case("k-zero", KM + " --k 0", ("--k", "positive integer")),
    Case("range-negative", KM + " --range -1", ("--range", "positive number")),
    Case("breathe-negative", KM + " --breathe -1", ("--breathe", "integer >= 0")),
    Case("k-with-all-kinds", KM.replace("--kind plan", "--kind all") + " --k 6", ("--k", "a single --kind")),
    Case("out-is-file", KM, ("--out", "a file at"), _file("out"), absent=(), unchanged=("{tmp}/out",)),
    Case("output-exists", KM, ("kmeans_plan_6.npz already exists",), _file("out/kmeans_plan_6.npz", "mine"),
         absent=("{tmp}/out/kmeans_plan_6_coverage.json",), unchanged=("{tmp}/out/kmeans_plan_6.npz",)),
]

TR = "train {tmp}/cfg.py --work-dir {tmp}/out --device cpu"
TRE = "train {ego} --work-dir {tmp}/out --device cpu --set data.infos_dir={infos}"
TRAIN = [
    Case("config-syntax-error", TR, ("cfg.py", "syntax error at line 2"), _config("x = 1\nconfig = (\n")),
    Case("config-import-error", TR, ("cfg.py", "ModuleNotFoundError at line 1", "no_such_mod"),
         _config("import no_such_mod\n")),
    Case("config-raises", TR, ("cfg.py", "ZeroDivisionError at line 2"), _config("a = 1\nb = a / 0\n")),
    Case("config-unknown-field", TR, ("cfg.py", "TypeError", "hidn"),
         _config("from ddeval_plugins.baselines.configs import EgoMLPConfig\nconfig = EgoMLPConfig(hidn=3)\n")),
    Case("config-no-config", TR, ("cfg.py", "module-level `config"), _config("x = 1\n")),
    Case("config-not-dataclass", TR, ("cfg.py", "a dataclass instance", "found dict"), _config("config = {}\n")),
    Case("config-not-experiment", TR, ("cfg.py", "Experiment(model=", "EgoMLPConfig"),
         _config("from ddeval_plugins.baselines.configs import EgoMLPConfig\nconfig = EgoMLPConfig()\n")),
    Case("config-is-directory", TR, ("cfg.py", "a directory"), _dir("cfg.py")),
    Case("config-missing", TR, ("cfg.py", "no file"),),
    Case("iterations-negative", TRE + " --set train.iterations=-5",
         ("train.iterations: expected a positive integer, found -5",)),
    Case("batch-size-zero", TRE + " --set data.batch_size=0", ("data.batch_size: expected a positive integer",)),
    Case("lr-zero", TRE + " --set train.lr=0", ("train.lr: expected a positive number, found 0.0",)),
    Case("model-size-zero", TRE + " --set model.hidden=0", ("model.hidden: expected a positive integer, found 0",)),
    Case("model-count-negative", TRE.replace("{ego}", os.path.join(ROOT, "configs", "tiny_stage1.py"))
         + " --set model.num_det_anchors=-3", ("model.num_det_anchors: expected a positive integer, found -3",)),
    Case("warmup-ratio-above-one", TRE + " --set train.warmup_ratio=1.5", ("train.warmup_ratio", "(0.0, 1.0]")),
    Case("set-wrong-type", TRE + " --set train.iterations=abc", ("--set train.iterations", "expected int")),
    Case("set-unknown-key", TRE + " --set train.iteratons=5", ("iteratons", "did you mean 'iterations'")),
    Case("set-no-equals", TRE + " --set train.iterations", ("--set", "key=value")),
    Case("threads-zero", TRE + " --threads 0", ("--threads", "positive integer")),
    Case("work-dir-is-file", TRE, ("--work-dir", "a file at"), _file("out"), absent=(), unchanged=("{tmp}/out",)),
    Case("infos-dir-missing", TRE.replace("{infos}", "{tmp}/nope"), ("nope", "train.pkl")),
    Case("train-split-missing", TRE + " --set data.train_split=nope", ("nope.pkl", "info files")),
    Case("infos-without-fields", TRE.replace("{infos}", "{tmp}/bare"), ("info 0 (token a)", "missing ['gt_ego_fut"),
         lambda env: _bare_infos(env.tmp / "bare", "train"),
         absent=("{tmp}/out/latest.json",)),  # the work dir holds config.json: resumable, no checkpoint
]

TE = "test {ego} --data {infos} --checkpoint {tmp}/ckpt.pt --out {tmp}/out --device cpu"
TEC = "test {cv} --data {infos} --out {tmp}/out --device cpu"
TEST = [
    Case("checkpoint-of-no-model", TE, ("ckpt.pt", "a ddeval checkpoint", "keys ['a']"), _torch(lambda: {"a": 1})),
    Case("checkpoint-a-tensor", TE, ("ckpt.pt", "a dict of tensors", "found Tensor"), _torch(lambda: torch.zeros(3))),
    Case("checkpoint-not-torch", TE, ("ckpt.pt", "not a plain torch checkpoint"), _file("ckpt.pt", "garbage")),
    Case("checkpoint-truncated", TE, ("ckpt.pt", "truncated or corrupted"),
         _both(_torch(lambda: {"w": torch.zeros(1000)}), lambda env: _truncate(env.tmp / "ckpt.pt"))),
    Case("checkpoint-of-another-model", TE, ("ckpt.pt", "does not match the model", "unexpected in checkpoint (1): w"),
         _torch(lambda: {"format": "ddeval.checkpoint", "format_version": 1, "iteration": 3,
                         "model": {"w": torch.zeros(2)}})),
    Case("checkpoint-missing", TE, ("--checkpoint", "ckpt.pt", "nothing there")),
    Case("checkpoint-empty-dir", TE, ("no checkpoint in", "ckpt.pt"), _dir("ckpt.pt")),
    Case("checkpoint-needed", TEC.replace("{cv}", "{ego}"), ("--checkpoint", "a checkpoint for")),
    Case("out-is-directory", TEC, ("--out", "a directory"), _dir("out"), absent=("{tmp}/out/predictions.json",)),
    Case("out-exists", TEC, ("already exists",), _file("out", "mine"), absent=(), unchanged=("{tmp}/out",)),
    Case("out-under-a-file", TEC.replace("{tmp}/out", "{tmp}/f/out.json"), ("--out", "a file at"), _file("f"),
         absent=(), unchanged=("{tmp}/f",)),
    Case("data-missing", TEC.replace("{infos}", "{tmp}/nope"), ("--data", "nope", "nothing there")),
    Case("split-missing", TEC + " --split nope", ("split 'nope'", "nope.pkl")),
    Case("infos-truncated", TEC, ("val.pkl", "does not unpickle"), lambda env: _truncate(env.infos / "val.pkl")),
    Case("infos-without-fields", TEC.replace("{infos}", "{tmp}/bare"), ("info 0 (token a)", "missing ['gt_ego_fut"),
         lambda env: _bare_infos(env.tmp / "bare", "val")),
]


TINY2 = os.path.join(ROOT, "configs", "tiny_stage2.py")
CFE = "cache-features {ego} --checkpoint {tmp}/ckpt.pt --data {infos} --split val --out {tmp}/out --device cpu"
CF = CFE.replace("{ego}", TINY2) + " --set data.input_size=(176,64) --set model.ego_feature_map_scale=(2,6)"
CACHE_FEATURES = [
    Case("checkpoint-missing", CF, ("--checkpoint", "ckpt.pt", "nothing there")),
    Case("checkpoint-not-torch", CF, ("ckpt.pt", "not a plain torch checkpoint"), _file("ckpt.pt", "garbage")),
    Case("checkpoint-of-another-model", CF, ("--checkpoint", "ckpt.pt", "missing (", "unexpected (1): w"),
         _torch(lambda: {"w": torch.zeros(2)})),
    Case("config-not-a-planner", CFE, ("EgoMLPConfig", "feature_cache_key()"),
         _file("ckpt.pt")),
    Case("data-missing", CF.replace("{infos}", "{tmp}/nope"), ("--data", "nope", "nothing there")),
    Case("split-missing", CF.replace("--split val", "--split nope"), ("nope.pkl", "info files"), _file("ckpt.pt")),
    Case("out-is-file", CF, ("--out", "a file at"), _file("out"), absent=(), unchanged=("{tmp}/out",)),
    Case("out-exists", CF, ("out/val already exists", "--overwrite"),
         _both(_file("ckpt.pt"), _file("out/val/manifest.json", "{}")), absent=(),
         unchanged=("{tmp}/out/val/manifest.json",)),
    Case("threads-zero", CF + " --threads 0", ("--threads", "positive integer")),
]

SC = "score --pred {pred} --gt {infos} --out {tmp}/out"
SCORE = [
    Case("pred-directory", SC.replace("{pred}", "{tmp}"), ("a predictions file", "a directory")),
    Case("pred-truncated", SC, ("pred.json", "not JSON"), lambda env: _truncate(env.pred)),
    Case("pred-missing", SC.replace("{pred}", "{tmp}/nope.json"), ("nope.json", "no such file")),
    Case("pred-wrong-shape", SC, ("pred.json",), lambda env: _write(env.pred, "[1, 2]")),
    Case("gt-missing", SC.replace("--gt {infos}", "--gt {tmp}/nope"), ("GT cache", "index.json")),
    Case("gt-index-truncated", SC, ("index.json", "valid JSON"),
         lambda env: _truncate(env.infos / "gt_cache" / "index.json")),
    Case("gt-index-a-list", SC, ("index.json", "a JSON object", "a JSON list"),
         lambda env: _write(env.infos / "gt_cache" / "index.json", "[]")),
    Case("gt-npz-corrupt", SC, ("val.npz", "SHA-256"), lambda env: _truncate(env.infos / "gt_cache" / "val.npz")),
    Case("split-missing", SC + " --split nope", ("a split 'nope'", "splits ['train', 'val']")),
    Case("protocol-unknown", SC + " --protocol nope", ("--protocol", "invalid choice")),
    Case("out-is-file", SC, ("--out", "a file at"), _file("out"), absent=(), unchanged=("{tmp}/out",)),
    Case("metrics-exist", SC, ("metrics.json already exists",), _file("out/metrics.json", "mine"),
         absent=("{tmp}/out/per_sample_sparsedrive.csv",), unchanged=("{tmp}/out/metrics.json",)),
]

CO = "compare {tmp}/m.json"
COMPARE = [
    Case("metrics-truncated", CO, ("m.json", "JSONDecodeError"), _file("m.json", '{"schema": ')),
    Case("metrics-directory", CO, ("m.json", "IsADirectoryError"), _dir("m.json")),
    Case("metrics-missing", CO, ("m.json", "FileNotFoundError")),
    Case("metrics-other-schema", CO, ("m.json", "schema 'ddeval.metrics'"), _file("m.json", "[]")),
    Case("digits-negative", "compare --published --digits -1", ("--digits", "integer >= 0")),
    Case("nothing-to-compare", "compare", ("metrics.json files and/or --published",)),
]

MS = "make-synthetic --preset tiny --out {tmp}/out --workers 1"
MAKE_SYNTHETIC = [
    Case("out-is-file", MS, ("--out", "a file at"), _file("out"), absent=(), unchanged=("{tmp}/out",)),
    Case("out-exists", MS, ("already exists", "--overwrite"), _file("out/mine.txt"), absent=(),
         unchanged=("{tmp}/out/mine.txt",)),
    Case("image-size-too-small", MS + " --image-size 10 10", ("--image-size", "between 64 and 4096")),
    Case("image-size-zero", MS + " --image-size 0 100", ("--image-size", "positive integer")),
    Case("workers-zero", MS.replace("--workers 1", "--workers 0"), ("--workers", "positive integer")),
    Case("preset-unknown", MS.replace("tiny", "huge"), ("--preset", "invalid choice")),
]

DM = "demo --preset tiny --data {tmp}/data --out {tmp}/out --workers 1"
DEMO = [
    Case("data-is-file", DM, ("--data", "found a file"), _file("data"), unchanged=("{tmp}/data",)),
    Case("data-not-a-dataroot", DM, ("--data", "a folder without v1.0-mini/"), _file("data/photo.jpg"),
         absent=("{tmp}/out", "{tmp}/data/v1.0-mini"), unchanged=("{tmp}/data/photo.jpg",)),
    Case("out-is-file", DM, ("--out", "a file at"), _file("out"), absent=("{tmp}/data",), unchanged=("{tmp}/out",)),
    Case("workers-zero", DM.replace("--workers 1", "--workers 0"), ("--workers", "positive integer")),
    Case("seed-not-integer", DM + " --seed abc", ("--seed", "expected an integer")),
]

TABLE: Dict[str, List[Case]] = {"create-data": CREATE_DATA, "kmeans": KMEANS, "train": TRAIN, "test": TEST,
                                "cache-features": CACHE_FEATURES, "score": SCORE, "compare": COMPARE,
                                "make-synthetic": MAKE_SYNTHETIC, "demo": DEMO}
CASES = [pytest.param(command, case, id=f"{command}:{case.id}") for command, cases in TABLE.items()
         for case in cases]


# ------------------------------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def pred(infos, tmp_path_factory) -> str:
    """A valid predictions file of the val split: the GT future of each sample as its plan."""
    from ddeval.data.gt_cache import load_gt_cache
    from ddeval.eval.predictions import make_meta, write_predictions

    cache = load_gt_cache(infos, "val")
    path = str(tmp_path_factory.mktemp("pred") / "pred.json")
    results = {t: {"plan": cache.arrays["ego_fut"][i]} for i, t in enumerate(cache.tokens)}
    write_predictions(path, make_meta("gt_future", command=False, command_source="none"), results)
    return path


def _mirror_root(src: str, dst: Path) -> Path:
    """A dataroot whose tables, map expansions and can_bus link are its own (safe to corrupt); the rest links."""
    dst.mkdir()
    for name in os.listdir(src):
        if name not in ("maps", "v1.0-mini"):
            os.symlink(os.path.join(src, name), dst / name)
    shutil.copytree(os.path.join(src, "v1.0-mini"), dst / "v1.0-mini")
    (dst / "maps" / "expansion").mkdir(parents=True)
    for name in os.listdir(os.path.join(src, "maps")):
        if name != "expansion":
            os.symlink(os.path.join(src, "maps", name), dst / "maps" / name)
    for loc in LOCATIONS:
        os.symlink(os.path.join(src, "maps", "expansion", f"{loc}.json"), dst / "maps" / "expansion" / f"{loc}.json")
    return dst


@pytest.fixture
def env(tiny_root, infos, pred, tmp_path) -> Env:
    shutil.copytree(infos, tmp_path / "infos", ignore=shutil.ignore_patterns("both.pkl", "train_valid.pkl"))
    shutil.copy(pred, tmp_path / "pred.json")
    return Env(tmp_path / "case", _mirror_root(tiny_root, tmp_path / "root"), tmp_path / "infos",
               tmp_path / "pred.json")


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _run(argv: List[str], capsys) -> Tuple[int, str]:
    try:
        code = main(["--quiet", *argv])
    except SystemExit as exc:  # argparse's own errors
        code = exc.code
    return int(code), capsys.readouterr().err


# ------------------------------------------------------------------------------------------------ the test
@pytest.mark.parametrize("command, case", CASES)
def test_bad_input_is_one_line_exit_2_and_writes_nothing(command: str, case: Case, env: Env, capsys) -> None:
    env.tmp.mkdir()
    if case.setup:
        case.setup(env)
    before = {p: _digest(Path(env.fmt(p))) for p in case.unchanged}
    code, err = _run(env.fmt(case.argv).split(), capsys)
    errors = [line for line in err.splitlines() if "error:" in line]
    assert code == 2, err
    assert "Traceback" not in err and "internal error" not in err, err
    assert len(errors) == 1 and errors[0] == err.strip().splitlines()[-1], err
    assert errors[0].startswith(f"ddeval {command}: error:") or errors[0].startswith("ddeval "), err
    for text in case.expect:
        assert env.fmt(text) in errors[0], (text, errors[0])
    for p in case.absent:
        assert not os.path.exists(env.fmt(p)), f"{env.fmt(p)} was written"
    assert {p: _digest(Path(env.fmt(p))) for p in case.unchanged} == before
    leftovers = [str(p) for p in env.tmp.parent.rglob("*-tmp-*")] + [str(p) for p in env.tmp.rglob("*.partial-*")]
    assert not leftovers, leftovers


def test_at_least_forty_cases() -> None:
    assert len(CASES) >= 40 and all(len(cases) >= 5 for cases in TABLE.values())


# ------------------------------------------------------------------------------------------------ the CLI's handler
def test_internal_error_is_a_bug_line_exit_1(monkeypatch, capsys) -> None:
    import ddeval.eval.compare as compare

    def broken(*args, **kwargs):
        return 1 / 0

    monkeypatch.setattr(compare, "compare", broken)
    code, err = _run(["compare", "--published"], capsys)
    assert code == 1 and "Traceback" not in err
    assert err.strip() == ("ddeval compare: internal error (a bug, please report it with --log-level DEBUG output): "
                           "ZeroDivisionError: division by zero")
    try:
        code = main(["--log-level", "DEBUG", "compare", "--published"])
    finally:
        err = capsys.readouterr().err
    assert code == 1 and "Traceback" in err and "ZeroDivisionError" in err


def test_debug_shows_the_traceback_of_an_input_error(tmp_path, capsys) -> None:
    (tmp_path / "m.json").write_text("[]")
    code = main(["--log-level", "DEBUG", "compare", str(tmp_path / "m.json")])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" in err and err.strip().splitlines()[-1].startswith("ddeval compare: error:")


def test_os_error_on_a_path_is_exit_2_with_the_path(monkeypatch, tmp_path, capsys) -> None:
    import ddeval.eval.compare as compare

    def denied(*args, **kwargs):
        raise PermissionError(13, "Permission denied", str(tmp_path / "locked.json"))

    monkeypatch.setattr(compare, "load_metrics_runs", denied)
    code, err = _run(["compare", "--published"], capsys)
    assert code == 2
    assert err.strip() == (f"ddeval compare: error: {tmp_path / 'locked.json'}: expected permission to read / write "
                           "it, found permission denied; fix the permissions or choose another path")


def test_argtypes_and_config_messages_name_the_key() -> None:
    from ddeval.config import ConfigError, load_config

    with pytest.raises(ConfigError) as exc:
        load_config(EGO_MLP, ["train.iterations=-5", "train.log_interval=0", "data.num_workers=-1"])
    assert str(exc.value) == ("data.num_workers: expected an integer >= 0, found -1; train.iterations: expected a "
                              "positive integer, found -5; train.log_interval: expected a positive integer, found 0; "
                              "fix the config file or its --set override")


def test_a_good_run_after_a_failed_one_is_not_blocked(tiny_root, env: Env, capsys) -> None:
    """Nothing a failed create-data left blocks the next run; create-data and score publish complete folders with
    the ordinary folder mode."""
    env.tmp.mkdir()
    _truncate(_table("sample")(env))
    assert _run(env.fmt(CD).split(), capsys)[0] == 2
    shutil.copy(os.path.join(tiny_root, "v1.0-mini", "sample.json"), _table("sample")(env))
    code, err = _run(env.fmt(CD).split(), capsys)
    assert code == 0, err
    assert sorted(os.listdir(env.tmp / "out")) == ["gt_cache", "train.pkl", "val.pkl"]
    assert sorted(os.listdir(env.tmp / "out" / "gt_cache")) == ["index.json", "train.npz", "val.npz"]
    umask = os.umask(0)
    os.umask(umask)
    assert os.stat(env.tmp / "out").st_mode & 0o777 == 0o777 & ~umask
    code, err = _run(env.fmt("score --pred {pred} --gt {tmp}/out --out {tmp}/scored --protocol vad").split(), capsys)
    assert code == 0, err
    assert sorted(os.listdir(env.tmp / "scored")) == ["metrics.json", "per_sample_vad.csv"]
    assert not list(env.tmp.rglob("*-tmp-*"))


def test_a_reader_that_leaves_early_ends_the_command_quietly() -> None:
    """`ddeval ... | head -1`: a broken pipe is no bug line and no traceback (exit 141, as other command-line tools)."""
    import subprocess
    import sys

    code = ("import sys; import ddeval.eval.compare as c; from ddeval.cli import main\n"
            "def run(args):\n    for _ in range(200000): print('row')\n    return 0\n"
            "c.run = run; sys.exit(main(['compare', '--published']))")
    # the pipeline's status (pipefail: the command's) goes to the stream's end, after anything the command wrote
    proc = subprocess.run(f"set -o pipefail; {sys.executable} -c \"{code}\" | head -1; echo status $? >&2",
                          shell=True, capture_output=True, text=True, executable="/bin/bash", timeout=60)
    assert proc.stdout == "row\n" and proc.stderr == "status 141\n"
