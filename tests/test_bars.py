"""Progress bars draw on stderr: stdout carries only what a command means to print."""


def test_progress_bar_draws_on_stderr(capsys):
    from softennet.bars import progress_bar

    with progress_bar() as bar:
        task = bar.add_task("counting", total=2)
        bar.advance(task, 2)
    out, err = capsys.readouterr()
    assert out == "" and "counting" in err


def test_phantom_rendering_progress_stays_off_stdout(tiny_config, tmp_path, capsys):
    """`FRAMES=$(python -c "...render...")` must capture the path alone, not the bar."""
    from softennet.data.phantom import ensure_phantom, options_from_config

    options = options_from_config(tiny_config(**{"data.phantom.seed": 11}).data.phantom)
    ensure_phantom(options, tmp_path / "cache", progress=True)
    out, err = capsys.readouterr()
    assert out == "" and "phantom" in err


# ---------------------------------------------------------------------------------------------
# result code draws nothing: it reports progress events, the commands draw them


# Digest-covered modules that still print, with why; each must still print (else drop it here).
STILL_PRINTING = {
    # the fused kernel's one-line build notice on stderr; that module is being reworked separately
    "nets/pac_cpu.py": "print",
}
PRESENTATION_MODULES = ("rich", "tqdm", "logging", "softennet.bars", "softennet.commands")


def _presentation_in(path):
    """What in the Python module at ``path`` draws or prints: imports of :data:`PRESENTATION_MODULES`,
    calls of ``print``, ``progress_bar`` or ``logging.basicConfig``, uses of ``sys.stdout``/``sys.stderr``."""
    import ast

    found = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                 else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
        found += [f"import {n}" for n in names if n.split(".")[0] in ("rich", "tqdm", "logging")
                  or any(n == m or n.startswith(m + ".") for m in PRESENTATION_MODULES)]
        if isinstance(node, ast.Call):
            func = node.func
            name = func.id if isinstance(func, ast.Name) else func.attr if isinstance(func, ast.Attribute) else ""
            if name in ("print", "progress_bar", "basicConfig", "track"):
                found.append(name)
        if isinstance(node, ast.Attribute) and node.attr in ("stdout", "stderr") \
                and isinstance(node.value, ast.Name) and node.value.id == "sys":
            found.append(f"sys.{node.attr}")
    return found


def test_digest_covered_modules_draw_and_print_nothing():
    from softennet.fingerprint import PACKAGE_ROOT, code_files

    modules = [rel for rel in code_files() if rel.suffix == ".py"]
    assert len(modules) > 20 and any(rel.as_posix() == "evaluation/metrics.py" for rel in modules)
    found = {rel.as_posix(): _presentation_in(PACKAGE_ROOT / rel) for rel in modules}
    offenders = {name: what for name, what in found.items() if what and name not in STILL_PRINTING}
    assert not offenders, offenders
    for name, what in STILL_PRINTING.items():
        assert what in found[name], f"{name} no longer prints: drop it from STILL_PRINTING"


def test_the_presentation_check_finds_a_bar_and_a_print(tmp_path):
    source = tmp_path / "m.py"
    source.write_text("import sys\nfrom rich.progress import Progress\n\ndef f():\n    print('x', file=sys.stderr)\n")
    assert _presentation_in(source) == ["import rich.progress", "print", "sys.stderr"]


def _edit(path, old, new):
    text = path.read_text(encoding="utf-8")
    assert old in text, (path, old)
    path.write_text(text.replace(old, new), encoding="utf-8")


def test_editing_a_bar_text_changes_no_code_digest(tmp_path):
    """A copy of the package with the bars' and the eval command's texts edited has the same code
    digest as this package; an edit of a digest-covered module does change it."""
    import shutil

    from softennet.fingerprint import PACKAGE_ROOT, code_digest

    copy = tmp_path / "softennet"
    shutil.copytree(PACKAGE_ROOT, copy, ignore=shutil.ignore_patterns("__pycache__", "*.so"))
    original = code_digest()
    assert code_digest(copy) == original
    _edit(copy / "bars.py", '"eval": "[bold]eval[/] {label}"', '"eval": "[bold]evaluating[/] the {label} split"')
    _edit(copy / "commands" / "eval.py", 'help="no progress bar"', 'help="no progress bars"')
    _edit(copy / "events.py", '"frames evaluated (label: the split)"', '"frames evaluated so far"')
    assert code_digest(copy) == original
    _edit(copy / "evaluation" / "metrics.py", "MIN_EVAL_DEPTH = 1e-3", "MIN_EVAL_DEPTH = 2e-3")
    assert code_digest(copy) != original


def test_events_become_bars_on_stderr(capsys):
    from softennet.bars import event_bars
    from softennet.events import emit

    with event_bars() as progress:
        for step in (1, 2):
            emit(progress, "train", step, 4, epoch=0, losses={"total": 0.5}, pairs_per_s=3.0)
        emit(progress, "eval", 3, 3, "val")
        emit(progress, "decode", 7, None, "clip.mp4")
    out, err = capsys.readouterr()
    assert out == ""
    assert "train ep 0" in err and "2/4" in err and "total=0.500" in err and "3.0 pairs/s" in err
    assert "eval val" in err and "3/3" in err and "decoding clip.mp4" in err
    with event_bars(enabled=False) as progress:
        assert progress is None
        emit(progress, "eval", 1, 1)  # None: nothing


def test_progress_that_is_not_a_callback_is_refused():
    import pytest

    from softennet.events import ProgressEvent, check_progress, emit

    with pytest.raises(TypeError, match=r"progress: expected a callable .* got True .*event_bars"):
        emit(True, "eval", 1, 2)
    with pytest.raises(ValueError, match=r"unknown stage 'evaluate' \(expected one of train, eval, "):
        emit(print, "evaluate", 1, 2)
    got = []
    emit(got.append, "verify", 2, 5, "S1")
    assert got == [ProgressEvent("verify", 2, 5, "S1", {})] and check_progress(False) is None


def test_softennet_eval_prints_only_its_result_on_stdout(tmp_path, tiny_config, write_checkpoint, capsys):
    """The bars of `softennet eval` go to stderr; stdout is the metrics table, or with --json the
    JSON alone (parsed whole)."""
    import json

    import torch

    from softennet import cli
    from softennet.nets.softennet import SoftEnNet

    cfg = tiny_config(**{"model.tasks": ["lumen"], "model.pathway": "none"})
    torch.manual_seed(1)
    write_checkpoint(tmp_path / "run", cfg, SoftEnNet.from_config(cfg.model), "best")
    assert cli.main(["eval", str(tmp_path / "run"), "--max-frames", "4", "--frames-csv",
                     str(tmp_path / "frames.csv")]) == 0
    out, err = capsys.readouterr()
    assert "eval test" in err and "4/4" in err  # the bar
    # the bar (its label and count) only on stderr; the table title names the run folder, which holds
    # this test's name, so the bar is told by its count
    assert "4/4" not in out and "lumen_iou" in out and "best.pt on" in out
    assert cli.main(["eval", str(tmp_path / "run"), "--max-frames", "4", "--json", "--frames-csv",
                     str(tmp_path / "frames.csv")]) == 0
    out, _ = capsys.readouterr()
    metrics = json.loads(out)
    assert metrics["n_frames"] == 4 and metrics["split"] == "test" and 0 <= metrics["lumen_iou"] <= 1
