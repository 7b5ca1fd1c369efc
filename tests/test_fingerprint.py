"""Code digests from the syntax (comments and docstrings do not count), data fingerprints of the
phantom, folders and videos, the run's fingerprint.json, and the stale checker that compares them."""
import shutil
from pathlib import Path

import pytest

from softennet import fingerprint as F
from softennet.config import load_config
from softennet.sweep.stale import StaleChecker

PACKAGE = Path(F.__file__).resolve().parent


def test_the_syntax_digest_ignores_comments_docstrings_and_layout_but_not_code():
    base = 'def f(x):\n    """Doc."""\n    return x + 1  # one\n'
    same = [
        'def f(x):\n    """Another doc, longer."""\n    return x + 1\n',
        '# a header comment\n\n\ndef f(x):\n    return (x +\n            1)  # wrapped\n',
        '"""A module docstring."""\ndef f(x):\n    return x + 1\n',
    ]
    other = ['def f(x):\n    return x + 2\n', 'def f(x):\n    y = 0\n    return x + 1\n',
             'def f(x):\n    return x + 1\nMESSAGE = "a string that is not a docstring"\n']
    digest = F.source_digest(base)
    assert all(F.source_digest(s) == digest for s in same)
    assert len({digest, *(F.source_digest(s) for s in other)}) == 1 + len(other)
    with pytest.raises(Exception, match=r"broken\.py: cannot compute the code digest"):
        F.source_digest("def f(:\n", "broken.py")


def test_code_files_cover_the_torch_core_but_not_the_cli_reports_or_the_renderer():
    names = {p.as_posix() for p in F.code_files()}
    for needed in ("losses.py", "training/train.py", "config.py", "evaluation/metrics.py", "nets/softennet.py",
                   "geometry/warp.py", "data/pairs.py", "data/readers.py"):
        assert needed in names
    assert not any(n.startswith(("cli", "commands/", "report/", "sweep/", "data/phantom/")) for n in names)
    assert "deployment/export.py" not in names and "deployment/predict.py" not in names
    assert not any(n.startswith("deployment/") for n in names)
    assert "training/tblog.py" not in names and "evaluation/metrics.py" in names


def test_the_code_digest_follows_a_statement_in_a_copy_of_the_package(tmp_path):
    copy = tmp_path / "softennet"
    shutil.copytree(PACKAGE, copy, ignore=shutil.ignore_patterns("__pycache__"))
    digest = F.code_digest(copy)
    assert digest == F.code_digest(PACKAGE) and len(digest) == 16
    losses = copy / "losses.py"
    text = losses.read_text()
    losses.write_text(text + "\n# a comment only\n")
    assert F.code_digest(copy) == digest
    losses.write_text(text + "\n_UNUSED = 1\n")
    assert F.code_digest(copy) != digest
    losses.write_text(text)
    (copy / "report" / "build.py").write_text((copy / "report" / "build.py").read_text() + "\n_X = 2\n")
    assert F.code_digest(copy) == digest  # the report is not a code dependency of a run
    kernel = copy / "nets" / "kernel.cpp"  # a native source is digested by its bytes
    kernel.write_text("// v1\n")
    with_kernel = F.code_digest(copy)
    assert with_kernel != digest and "nets/kernel.cpp" in {p.as_posix() for p in F.code_files(copy)}
    kernel.write_text("// v2\n")
    assert F.code_digest(copy) != with_kernel


def test_phantom_fingerprint_follows_its_options_and_render_version(monkeypatch):
    from softennet.data.phantom import options as O

    a = F.data_fingerprint(load_config("cpu").data)
    assert a["kind"] == "phantom" and a["render_version"] == O.RENDER_VERSION
    assert F.data_fingerprint(load_config("cpu", {"data.phantom.seed": 1}).data)["digest"] != a["digest"]
    assert F.data_fingerprint(load_config("cpu", {"data.height": 32}).data) == a  # not a rendering option
    monkeypatch.setattr(O, "RENDER_VERSION", O.RENDER_VERSION + 1)
    assert F.data_fingerprint(load_config("cpu").data)["digest"] != a["digest"]


def _folder(root: Path, n=3) -> Path:
    for i in range(n):
        (root / "Frames_S1").mkdir(parents=True, exist_ok=True)
        (root / "Frames_S1" / f"FrameBuffer_{i:04d}.png").write_bytes(b"x" * (10 + i))
    (root / "cam.txt").write_text("1 0 0 0 1 0 0 0 1")
    (root / ".hidden").write_text("not data")
    (root / "notes.md").write_text("not data either")
    return root


def test_folder_fingerprint_names_and_sizes_cached_until_a_folder_changes(tmp_path):
    cache = tmp_path / "cache"
    root = _folder(tmp_path / "data")
    first = F.folder_fingerprint(root, cache)
    assert first["files"] == 4 and first["bytes"] == 10 + 11 + 12 + len("1 0 0 0 1 0 0 0 1")
    (entry,) = (cache / "fingerprints").iterdir()
    # moved elsewhere: same names and sizes, same fingerprint
    moved = tmp_path / "moved"
    shutil.copytree(root, moved)
    assert F.folder_fingerprint(moved, cache)["digest"] == first["digest"]
    (root / "notes.md").write_text("edited: not a data file")
    assert F.folder_fingerprint(root, cache) == first
    # the cache answers while no folder changed, even though a file grew in place ...
    (root / "Frames_S1" / "FrameBuffer_0000.png").write_bytes(b"y" * 99)
    assert F.folder_fingerprint(root, cache) == first
    # ... and the walk runs again once a folder's entries change
    (root / "Frames_S1" / "FrameBuffer_0003.png").write_bytes(b"z")
    again = F.folder_fingerprint(root, cache)
    assert again["digest"] != first["digest"] and again["files"] == 5
    assert F.folder_fingerprint(root, None) == again  # no cache: the same walk
    with pytest.raises(Exception, match="data folder does not exist"):
        F.folder_fingerprint(tmp_path / "absent")


def test_video_fingerprint_is_the_frame_cache_key(tmp_path):
    from softennet.data import video

    clip = tmp_path / "clip.mp4"
    clip.write_bytes(b"\0" * 64)  # only its path, size and mtime are read
    cfg = load_config("cpu", {"data.dataset": "frames", "data.root": str(clip), "data.frame_range": [2, 8]}).data
    fp = F.data_fingerprint(cfg)
    assert fp == {"kind": "video", "digest": video.cache_key(clip, 2, 8), "name": "clip.mp4"}


def test_run_fingerprint_keeps_the_first_attempt_and_lists_other_ones(tmp_path):
    cfg = load_config("cpu")
    now = F.run_fingerprint(cfg)
    assert now["code"]["digest"] == F.code_digest() and now["code"]["commit"] in (None, F.git_info()["commit"])
    assert F.write_run_fingerprint(tmp_path, now) is None
    assert F.write_run_fingerprint(tmp_path, now) is None  # a resume under the same code
    other = {**now, "code": {**now["code"], "digest": "0" * 16}}
    warning = F.write_run_fingerprint(tmp_path, other)
    assert warning.startswith("resumed under other code than the first attempt")
    recorded = F.read_run_fingerprint(tmp_path)
    assert recorded["code"] == now["code"] and recorded["resumed"] == [other]
    assert F.write_run_fingerprint(tmp_path, other, resuming=False) is None  # a start from scratch: a new record
    assert F.read_run_fingerprint(tmp_path) == {**other, "resumed": []}


def test_stale_checker_compares_code_and_data_and_names_the_commit(tmp_path):
    cfg = load_config("cpu")
    checker = StaleChecker()
    fresh, legacy, mixed = tmp_path / "fresh", tmp_path / "legacy", tmp_path / "mixed"
    for d in (fresh, legacy, mixed):
        d.mkdir()
    F.write_run_fingerprint(fresh, F.run_fingerprint(cfg))
    assert checker.check(fresh, cfg.data) is None
    other_data = load_config("cpu", {"data.phantom.seed": 5}).data
    s = checker.check(fresh, other_data)
    assert (s.code, s.data) == (False, True) and s.reason.startswith("data changed")
    (legacy / "env.json").write_text('{"git": {"commit": "abcdef0123456789"}}')
    s = checker.check(legacy, cfg.data)
    assert s.code and s.commit == "abcdef0123456789" and "no fingerprint.json" in s.reason
    assert s.short == "no code digest recorded (trained at commit abcdef01)"
    recorded = F.run_fingerprint(cfg)
    F.write_run_fingerprint(mixed, {**recorded, "code": {"digest": "0" * 16, "commit": "1234567890ab", "dirty": False}})
    F.write_run_fingerprint(mixed, recorded)  # resumed under today's code: still trained partly by other code
    s = checker.check(mixed, cfg.data)
    assert (s.code, s.data, s.commit) == (True, False, "1234567890ab")
    assert s.short == "code changed since commit 12345678"
    unreadable = load_config("cpu", {"data.dataset": "ucl2019", "data.root": str(tmp_path / "elsewhere")}).data
    assert checker.current_data(unreadable) is None  # data that cannot be read now is not held against a run


def test_git_dirty_ignores_the_harness_outputs(tmp_path):
    """A changed tracked file makes the checkout dirty, except under reports/ and runs/, which the
    harness itself rewrites while runs train (reproduce's stages.json)."""
    import shutil
    import subprocess

    from softennet.runfiles import OUTPUT_DIRS, git_info

    if shutil.which("git") is None:
        pytest.skip("git not installed")
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-C", str(tmp_path)]
    for d in ("softennet", *OUTPUT_DIRS):
        (tmp_path / d).mkdir()
        (tmp_path / d / "f.txt").write_text("a\n")
    subprocess.run([*git, "init", "-q"], check=True)
    subprocess.run([*git, "add", "-A"], check=True)
    subprocess.run([*git, "commit", "-qm", "init"], check=True)
    assert git_info(tmp_path / "softennet")["dirty"] is False
    for d in OUTPUT_DIRS:
        (tmp_path / d / "f.txt").write_text("b\n")
    assert git_info(tmp_path / "softennet")["dirty"] is False
    (tmp_path / "softennet" / "f.txt").write_text("b\n")
    info = git_info(tmp_path / "softennet")
    assert info["dirty"] is True and len(info["commit"]) == 40


def _digest_table(text):
    """{module: "yes" | "no"} of the table in docs/runs.md headed ``| module | in the code digest |``."""
    import re

    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if re.match(r"\s*\| module \| in the code digest \|", line))
    rows = {}
    for line in lines[start + 2:]:
        if not line.strip().startswith("|"):
            break
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        rows[cells[0].strip("`").rstrip("/")] = cells[1]
    return rows


def test_docs_runs_md_lists_the_digest_modules_of_the_code():
    rows = _digest_table((Path(__file__).resolve().parents[1] / "docs" / "runs.md").read_text(encoding="utf-8"))
    assert {m for m, covered in rows.items() if covered == "yes"} == {d.rstrip("/") for d in F.CODE_DEPENDENCIES}
    assert {m for m, covered in rows.items() if covered == "no"} == set(F.CODE_EXCLUDED)
    # the sources digested by their bytes (the C++ kernel) are named too
    text = (Path(__file__).resolve().parents[1] / "docs" / "runs.md").read_text(encoding="utf-8")
    for rel in F.code_files():
        if rel.suffix != ".py":
            assert f"`{rel.as_posix()}`" in text, rel


def test_the_digest_table_parser_reads_rows_until_the_table_ends():
    text = "x\n  | module | in the code digest | what |\n  |:--|:--|:--|\n  | `a/` | yes | . |\n  | `b.py` | no | . |\n\n| `c` | yes |"
    assert _digest_table(text) == {"a": "yes", "b.py": "no"}
