"""Staged folder publishing: markers last, and pruning of the subfolders a writer owns wholly."""
from pathlib import Path

from ddeval.fileio import publish_folder


def _tree(root: Path, files: dict) -> None:
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)


def _read(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_text() for p in sorted(root.rglob("*")) if p.is_file()}


def test_publish_replaces_namesakes_and_prunes_only_owned_subfolders(tmp_path):
    old = {"manifest.json": "old", "samples/000000.npz": "a", "samples/000001.npz": "b", "samples/000002.npz": "c",
           "notes.txt": "the user's"}
    for prune, kept in (((), {"samples/000001.npz": "b", "samples/000002.npz": "c"}), (("samples",), {})):
        out, stage = tmp_path / f"out{len(prune)}", tmp_path / f"stage{len(prune)}"
        _tree(out, old)
        _tree(stage, {"manifest.json": "new", "samples/000000.npz": "A"})
        publish_folder(stage, out, last=("manifest.json",), prune=prune)
        assert _read(out) == {"manifest.json": "new", "notes.txt": "the user's", "samples/000000.npz": "A", **kept}


def test_publish_into_an_absent_folder_is_one_rename(tmp_path):
    stage, out = tmp_path / "stage", tmp_path / "out"
    _tree(stage, {"manifest.json": "new", "samples/000000.npz": "A"})
    publish_folder(stage, out, last=("manifest.json",), prune=("samples",))
    assert not stage.exists() and _read(out) == {"manifest.json": "new", "samples/000000.npz": "A"}
