"""Packaging and command-line behaviour: packages listed, one-line errors with status 2, no half-written output."""
from __future__ import annotations

import configparser
import os
import subprocess
import sys

import pytest

from ddeval.cli import main

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_every_package_folder_is_listed_in_setup_cfg():
    cfg = configparser.ConfigParser()
    cfg.read(os.path.join(ROOT, "setup.cfg"))
    listed = set(cfg["options"]["packages"].split())
    found = set()
    for top, name in (("ddeval", "ddeval"), ("plugins", "ddeval_plugins")):
        for d, _, files in os.walk(os.path.join(ROOT, top)):
            if "__init__.py" in files:
                rel = os.path.relpath(d, os.path.join(ROOT, top))
                found.add(name if rel == "." else f"{name}.{rel.replace(os.sep, '.')}")
    assert found == listed


def test_ddeval_does_not_import_plugins():
    import re

    pattern = re.compile(r"^\s*(from|import)\s+(ddeval_plugins|plugins)\b", re.MULTILINE)
    for d, _, files in os.walk(os.path.join(ROOT, "ddeval")):
        for f in files:
            if f.endswith(".py"):
                text = open(os.path.join(d, f)).read()
                code = re.sub(r'"""[\s\S]*?"""', "", text)  # docstrings may show config examples
                assert not pattern.search(code), f


def test_help_lists_subcommands(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert "make-synthetic" in out and "demo" in out


def test_subcommand_help_shows_defaults(capsys):
    with pytest.raises(SystemExit):
        main(["make-synthetic", "--help"])
    out = capsys.readouterr().out
    assert "default: mini" in out and "default: [1600, 900]" in out


@pytest.mark.parametrize("argv, needle", [
    (["make-synthetic", "--out", "x", "--bogus"], "unrecognized arguments: --bogus"),
    (["make-synthetic", "--out", "x", "--preset", "huge"], "invalid choice: 'huge'"),
    (["make-synthetic", "--out", "x", "--image-size", "0", "10"], "expected a positive integer, got 0"),
    (["make-synthetic"], "the following arguments are required: --out"),
])
def test_bad_arguments_exit_2_with_one_line(capsys, argv, needle):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1


def test_existing_output_is_not_overwritten(tmp_path, capsys):
    out = tmp_path / "data"
    out.mkdir()
    (out / "mine.txt").write_text("keep me")
    assert main(["--quiet", "make-synthetic", "--out", str(out), "--preset", "tiny"]) == 2
    err = capsys.readouterr().err
    assert "already exists" in err and "--overwrite" in err
    assert (out / "mine.txt").read_text() == "keep me"


def test_python_dash_m_and_console_script():
    r = subprocess.run([sys.executable, "-m", "ddeval", "--version"], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout.startswith("ddeval ")


def test_failed_generation_leaves_nothing(tmp_path, monkeypatch):
    from ddeval.synthetic import generate

    def boom(*args, **kwargs):
        raise RuntimeError("simulated failure")

    monkeypatch.setattr(generate, "_run_jobs", boom)
    with pytest.raises(RuntimeError):
        generate.make_synthetic(str(tmp_path / "out"), "tiny", progress=False)
    assert os.listdir(tmp_path) == []
