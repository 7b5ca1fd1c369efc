"""``softennet reproduce`` end to end on a one-variant phantom sweep (32 px, 2 steps): the stages call
the library, a failure arrives as an exception with its message (and is recorded), a rerun skips the
finished runs, and nothing written holds an absolute path of this machine."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from softennet.cli import main
from softennet.commands.reproduce import STAGES_FILE, JobOptions, StageError, reproduce
from softennet.errors import UserError
from softennet.paths import PHANTOM_CACHE_LABEL, holds_absolute_path

pytestmark = pytest.mark.slow


@pytest.fixture
def repo(tmp_path, phantom_cache, tiny_sweep, monkeypatch):
    """A working folder holding one tiny sweep; the job runs from it, as from the repository, with the
    phantom cache outside it (as ~/.cache is)."""
    tiny_sweep(tmp_path / "sweeps", [{"label": "softennet", "display": "SoftEnNet"}], name="tiny",
               base_overrides={"data.phantom.frames": 8}, select={"metric": "abs_rel", "mode": "min"},
               store="../runs", report={"title": "Tiny", "columns": ["abs_rel", "lumen_iou", "mean_iou"]})
    monkeypatch.setenv("SOFTENNET_CACHE", str(phantom_cache))
    monkeypatch.chdir(tmp_path)
    return tmp_path


def options(**kw) -> JobOptions:
    return JobOptions(**{"sweeps": ("sweeps/tiny.yaml",), "out": "reports/tiny", "executor": "inline",
                         "exporter": "torchscript", "latency_repeats": 0, **kw})


def read_json(path: Path) -> dict:
    return json.loads(Path(path).read_text())


def test_the_job_runs_every_stage_and_writes_no_absolute_path(repo):
    from softennet.report.readme import BEGIN, END, current_block

    (repo / "README.md").write_text(f"# Tiny\n\n{BEGIN}\n{END}\n\nafter\n")
    stages = reproduce(options(readme="README.md"))
    out = repo / "reports" / "tiny"
    assert list(stages) == ["sweeps", "report", "export", "render_heldout", "predict", "total_seconds"]
    # --readme: the report stage rewrote the README's results block, and says so
    assert stages["report"]["command"].endswith("--out reports/tiny --readme README.md")
    block = current_block((repo / "README.md").read_text())
    assert "softennet report sweeps/tiny.yaml --out reports/tiny --readme README.md" in block
    assert (repo / "README.md").read_text().endswith(f"{END}\n\nafter\n")
    assert read_json(out / STAGES_FILE) == stages
    assert stages["sweeps"]["trained"] == 1 and stages["sweeps"]["failed"] == 0
    assert stages["sweeps"]["command"] == "softennet sweep run sweeps/tiny.yaml --executor inline"
    assert (repo / "runs" / stages["export"]["run_id"] / "metrics.json").is_file()  # the store the spec names
    assert stages["export"]["verified"] is True and stages["export"]["label"] == "softennet"
    assert stages["predict"]["frames"] == 8
    frames = stages["render_heldout"]["frames"]
    assert frames.startswith(f"{PHANTOM_CACHE_LABEL}/") and frames.endswith("/Frames_S1")
    assert frames in stages["predict"]["command"]

    run_id = stages["export"]["run_id"]
    card = read_json(out / "model" / "model_card.json")
    assert card["source"]["run_dir"] == f"runs/{run_id}"
    predicted = read_json(out / "predict" / "predict.json")
    assert predicted["input"] == frames and predicted["reference"]["depth_folder"] == frames
    rows = [json.loads(line) for line in (out / "predict" / "lumen.jsonl").read_text().splitlines()]
    assert rows[0]["source"] == f"{frames}/FrameBuffer_0000.png"
    provenance = read_json(out / "report.json")["provenance"]
    assert provenance["sweeps"][0]["path"] == "sweeps/tiny.yaml" and provenance["sweeps"][0]["store"] == "runs"
    for record in (stages, card, predicted, provenance, rows):
        assert holds_absolute_path(record) == []
    assert holds_absolute_path([(out / "model" / "model_card.md").read_text()]) == []

    # a rerun trains nothing and redoes the quick stages from what is on disk
    again = reproduce(options(skip_predict=True))
    assert again["sweeps"]["already_done"] == 1 and again["sweeps"]["trained"] == 0
    assert "predict" not in again and read_json(out / STAGES_FILE) == again


def test_a_failed_run_stops_the_job_with_its_error_and_records_it(repo):
    spec = yaml.safe_load((repo / "sweeps" / "tiny.yaml").read_text())
    spec["base"]["model"] = {"pretrained": str(repo / "no-such-weights.pth")}  # valid config, fails in training
    (repo / "sweeps" / "tiny.yaml").write_text(yaml.safe_dump(spec))
    with pytest.raises(StageError, match=r"(?s)sweeps: 1 of 1 runs failed:.*no-such-weights\.pth.*"
                                         r"\(log: runs/[0-9a-f]{12}/log\.txt\)"):
        reproduce(options())
    stages = read_json(repo / "reports" / "tiny" / STAGES_FILE)
    assert list(stages) == ["sweeps"] and stages["sweeps"]["failed"] == 1
    assert stages["sweeps"]["error"].startswith("StageError: sweeps: 1 of 1 runs failed")
    assert not (repo / "reports" / "tiny" / "report.json").exists()


def test_a_readme_without_markers_stops_the_job_before_any_run(repo):
    (repo / "README.md").write_text("# no markers\n")
    with pytest.raises(UserError, match="README.md: expected one <!-- softennet:results:begin --> line"):
        reproduce(options(readme="README.md"))
    assert not (repo / "runs").exists() and not (repo / "reports").exists()


def test_unusable_data_stops_the_job_before_any_run(repo):
    spec = yaml.safe_load((repo / "sweeps" / "tiny.yaml").read_text())
    spec["base"]["data"]["test_sequences"] = ["S9"]  # valid config, but the data set has no such sequence
    (repo / "sweeps" / "tiny.yaml").write_text(yaml.safe_dump(spec))
    with pytest.raises(UserError, match=r"(?s)data check failed, nothing was launched:\n"
                                        r"phantom \(seed 0, 3 x 8 frames.*unknown sequences \['S9'\].*used by: tiny:softennet"):
        reproduce(options())
    assert "data check failed" in read_json(repo / "reports" / "tiny" / STAGES_FILE)["sweeps"]["error"]
    assert not (repo / "runs").exists()  # nothing launched, no store created


def test_bad_input_surfaces_as_the_library_error_and_the_cli_says_it(repo, capsys):
    missing = repo / "sweeps" / "absent.yaml"
    with pytest.raises(UserError, match="absent.yaml"):
        reproduce(options(sweeps=(str(missing),)))
    stages = read_json(repo / "reports" / "tiny" / STAGES_FILE)
    assert "absent.yaml" in stages["sweeps"]["error"]
    assert stages["sweeps"]["command"].startswith("softennet sweep run sweeps/absent.yaml ")
    rc = main(["reproduce", "--sweeps", "sweeps/absent.yaml", "--out", "reports/tiny", "--executor", "inline"])
    assert rc == 2 and "absent.yaml" in capsys.readouterr().err


def test_a_job_with_overrides_trains_other_runs_and_keeps_the_default_report(repo, capsys):
    from softennet.commands.reproduce import DEFAULT_OUT, changes_hash

    committed = repo / DEFAULT_OUT / "report.md"
    committed.parent.mkdir(parents=True)
    committed.write_text("the committed results\n")
    rc = main(["reproduce", "--sweeps", "sweeps/tiny.yaml", "--set", "train.max_steps_per_epoch=1", "--seeds", "3",
               "--executor", "inline", "--exporter", "torchscript", "--skip-predict"])
    assert rc == 0
    out = repo / f"{DEFAULT_OUT}+{changes_hash({'train.max_steps_per_epoch': 1}, (3,))}"
    assert f"the report goes to {out.relative_to(repo)}" in capsys.readouterr().err
    assert committed.read_text() == "the committed results\n"  # never replaced unless --out names it
    stages = read_json(out / STAGES_FILE)
    assert stages["overrides"] == {"set": {"train.max_steps_per_epoch": 1}, "seeds": [3]}
    assert stages["sweeps"]["trained"] == 1
    assert "--set train.max_steps_per_epoch=1 --seeds 3" in stages["sweeps"]["command"]
    run_id = stages["export"]["run_id"]
    config = yaml.safe_load((repo / "runs" / run_id / "config.yaml").read_text())
    assert config["train"]["max_steps_per_epoch"] == 1 and config["seed"] == 3
    assert read_json(repo / "runs" / run_id / "metrics.json")["global_step"] == 1
