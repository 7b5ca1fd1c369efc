"""portable_path: what reports, cards and stage records write instead of this machine's paths."""
from __future__ import annotations

from pathlib import Path

import pytest

from softennet.paths import PHANTOM_CACHE_LABEL, holds_absolute_path, phantom_cache_root, portable_path


@pytest.fixture
def layout(tmp_path, monkeypatch):
    repo, cache = tmp_path / "repo", tmp_path / "cache"
    (repo / "runs" / "abc").mkdir(parents=True)
    (cache / "1e74" / "Frames_S1").mkdir(parents=True)
    monkeypatch.setenv("SOFTENNET_CACHE", str(cache))
    monkeypatch.chdir(repo)
    return repo, cache


def test_inside_the_working_folder_is_relative_to_it(layout):
    repo, _ = layout
    assert portable_path(repo / "runs" / "abc") == "runs/abc"
    assert portable_path(str(repo / "runs" / "abc" / "best.pt")) == "runs/abc/best.pt"
    assert portable_path(repo) == "."


def test_inside_the_phantom_cache_is_relative_to_its_root(layout):
    _, cache = layout
    assert phantom_cache_root() == cache
    assert portable_path(cache / "1e74" / "Frames_S1") == f"{PHANTOM_CACHE_LABEL}/1e74/Frames_S1"
    assert portable_path(cache) == PHANTOM_CACHE_LABEL


def test_named_roots_and_base_replace_the_defaults(layout, tmp_path):
    repo, cache = layout
    other = tmp_path / "elsewhere" / "x.png"
    assert portable_path(other, roots={"<data>": tmp_path / "elsewhere"}) == "<data>/x.png"
    assert portable_path(repo / "runs" / "abc", base=repo / "runs") == "abc"


def test_relative_paths_stay_as_given_and_unknown_absolute_ones_too(layout):
    assert portable_path("runs/abc") == "runs/abc"
    assert portable_path(Path("../elsewhere/x")) == "../elsewhere/x"
    assert portable_path("/nonexistent-root-dir/x") == "/nonexistent-root-dir/x"


def test_symlinked_working_folder_is_still_recognised(layout, tmp_path, monkeypatch):
    repo, _ = layout
    link = tmp_path / "link"
    link.symlink_to(repo)
    monkeypatch.chdir(link)
    assert portable_path(repo / "runs" / "abc") == "runs/abc"


def test_home_folder_becomes_tilde(monkeypatch, tmp_path):
    home = tmp_path / "home"
    (home / "data").mkdir(parents=True)
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.setenv("SOFTENNET_CACHE", str(tmp_path / "cache"))
    (tmp_path / "work").mkdir()
    monkeypatch.chdir(tmp_path / "work")
    assert portable_path(home / "data" / "f.png") == "~/data/f.png"
    monkeypatch.chdir("/")  # the filesystem root is no base: everything would be "relative" to it
    assert portable_path(home / "data" / "f.png") == "~/data/f.png"


def test_holds_absolute_path_finds_them_anywhere_in_a_record():
    record = {"a": {"b": ["runs/x", "softennet predict m.onnx /root/.cache/y --out z"]},
              "formula": "(image - 0.45) / 0.225", "url": "https://github.com/x/y", "ratio": "1/2",
              "cache": f"{PHANTOM_CACHE_LABEL}/1e74/Frames_S1", "run": "(/work/main/runs/abc)"}
    assert holds_absolute_path(record) == ["softennet predict m.onnx /root/.cache/y --out z",
                                           "(/work/main/runs/abc)"]
    assert holds_absolute_path({"k": [str(Path.home() / "x")]}) == [str(Path.home() / "x")]
