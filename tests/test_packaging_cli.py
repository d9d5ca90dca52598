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


def _import_graph() -> dict:
    """module -> the package modules it imports anywhere in its file (module level or inside a function)."""
    import ast

    files = {}
    for top, name in (("ddeval", "ddeval"), ("plugins", "ddeval_plugins")):
        for d, _, names in os.walk(os.path.join(ROOT, top)):
            for f in names:
                if f.endswith(".py"):
                    rel = os.path.relpath(os.path.join(d, f), os.path.join(ROOT, top))[:-3].replace(os.sep, ".")
                    mod = name if rel == "__init__" else f"{name}.{rel}".removesuffix(".__init__")
                    files[mod] = os.path.join(d, f)
    graph = {}
    for mod, path in files.items():
        targets = set()
        package = mod if path.endswith("__init__.py") else mod.rpartition(".")[0]
        for node in ast.walk(ast.parse(open(path).read())):
            if isinstance(node, ast.Import):
                targets.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parts = package.split(".")[:len(package.split(".")) - node.level + 1]
                    base = ".".join(parts + ([node.module] if node.module else []))
                targets.add(base)
                targets.update(f"{base}.{a.name}" for a in node.names)
        graph[mod] = {t for t in targets if t in files and t != mod}
    return graph


def _cycles(graph: dict) -> list:
    """The strongly connected components with more than one module (Tarjan, iterative)."""
    index, low, stack, on, found, counter = {}, {}, [], set(), [], [0]
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is None:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[v])
                if low[v] == index[v]:
                    comp = []
                    while True:
                        x = stack.pop()
                        on.discard(x)
                        comp.append(x)
                        if x == v:
                            break
                    if len(comp) > 1:
                        found.append(sorted(comp))
            elif w not in index:
                index[w] = low[w] = counter[0]
                counter[0] += 1
                stack.append(w)
                on.add(w)
                work.append((w, iter(sorted(graph[w]))))
            elif w in on:
                low[v] = min(low[v], index[w])
    return found


def test_no_import_circles():
    """No module imports, at any depth or inside a function, a module that imports it back."""
    graph = _import_graph()
    assert graph["ddeval.engine.test"] >= {"ddeval.engine.inference", "ddeval.eval.results"}  # the graph is real
    assert _cycles(graph) == []


def test_the_cycle_finder_finds_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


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


def test_the_slow_first_order_names_existing_test_files():
    from conftest import SLOW_FIRST

    here = os.path.dirname(os.path.abspath(__file__))
    assert len(set(SLOW_FIRST)) == len(SLOW_FIRST)
    assert [n for n in SLOW_FIRST if not os.path.isfile(os.path.join(here, n + ".py"))] == []
