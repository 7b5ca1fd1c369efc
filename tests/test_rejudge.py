"""``softennet report --rejudge``: a saved report re-judged from the values its report.json recorded
gives what building it from the runs gives (intervals, marks, claims); a sweep and a report that do
not match are an error that writes nothing; a report of the earlier (bootstrap) method re-judges."""
from __future__ import annotations

import base64
import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from softennet.cli import main
from softennet.errors import UserError
from softennet.report.build import build_report
from softennet.report.readme import BEGIN, END, current_block, results_block
from softennet.report.rejudge import rejudge_report
from softennet.report.verdicts import METHOD
from softennet.sweep.spec import SweepOptions, load_sweep

REPO = Path(__file__).resolve().parents[1]
OLD_REPORT = Path(__file__).resolve().parent / "data" / "phantom_pseudo_old_method_report.json"

SPEC = """\
name: tiny
base: cpu
seeds: [0, 1, 2]
variants:
  - {label: depth, display: Depth, overrides: {model.tasks: [depth], model.pathway: none}}
  - {label: soft, display: Soft}
  - {label: simple, display: Simple, overrides: {model.pathway: conv}}
report: {columns: [abs_rel, rmse, lumen_iou]}
claims:
  - {name: soft beats simple, better: soft, than: simple, metrics: [abs_rel, lumen_iou], margin: 0.01}
  - {name: both beat depth, better: [soft, simple], than: depth, metrics: [rmse, abs_rel]}
"""
VALUES = {  # (label, seed) -> the run's table values; tests/conftest.py's write_frames spreads its frames around them
    ("depth", 0): {"abs_rel": 0.300, "rmse": 1.20}, ("depth", 1): {"abs_rel": 0.312, "rmse": 1.25},
    ("depth", 2): {"abs_rel": 0.305, "rmse": 1.22},
    ("soft", 0): {"abs_rel": 0.200, "rmse": 0.90, "lumen_iou": 0.800},
    ("soft", 1): {"abs_rel": 0.210, "rmse": 1.30, "lumen_iou": 0.815},
    ("soft", 2): {"abs_rel": 0.205, "rmse": 1.00, "lumen_iou": 0.808},
    ("simple", 0): {"abs_rel": 0.300, "rmse": 1.00, "lumen_iou": 0.810},
    ("simple", 1): {"abs_rel": 0.320, "rmse": 1.10, "lumen_iou": 0.805},
    ("simple", 2): {"abs_rel": 0.300, "rmse": 1.05, "lumen_iou": 0.807},
}
N_FRAMES = 8
README = f"# T\n\n{BEGIN}\nold block\n{END}\n"


@pytest.fixture
def built(tmp_path, write_frames):
    """(spec path, report dir, README): a report built from a tiny store, whose store is then removed."""
    from softennet.fingerprint import run_fingerprint, write_run_fingerprint

    spec_path = tmp_path / "tiny.yaml"
    spec_path.write_text(SPEC)
    root = tmp_path / "runs"
    for i, v in enumerate(load_sweep(spec_path).variants):
        run_dir = root / v.id
        run_dir.mkdir(parents=True)
        (run_dir / "status.json").write_text(json.dumps({"state": "done", "attempts": 1}))
        (run_dir / "metrics.json").write_text(json.dumps({**VALUES[v.label, v.seed], "n_frames": N_FRAMES}))
        write_frames(run_dir, VALUES[v.label, v.seed], seed=i, n_frames=N_FRAMES)
        write_run_fingerprint(run_dir, run_fingerprint(v.config))
    readme = tmp_path / "README.md"
    readme.write_text(README)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # every run is finished, fresh and has its frames
        build_report([spec_path], tmp_path / "report", store=root, figures=False, readme=readme)
    shutil.rmtree(root)  # re-judging never reads the runs
    return spec_path, tmp_path / "report", readme


def _json(report_dir: Path) -> dict:
    return json.loads((report_dir / "report.json").read_text())


def _statistics_of(data: dict) -> dict:
    """What the method computes: every cell's interval and mark, the columns' rankings, the claims."""
    cells = {(t["name"], r["label"], k): (c["ci"], c["shown_ci"], c["same_as_best"], c["mark"], c["shown"])
             for t in data["tables"] for r in t["rows"] for k, c in r["cells"].items()}
    return {"cells": cells, "rankings": [t["rankings"] for t in data["tables"]], "claims": data["claims"],
            "not_evaluated": data["claims_not_evaluated"], "statistics": data["statistics"]}


def _as_the_earlier_method_left_it(data: dict) -> dict:
    """``data`` with the statistics a report of the earlier method holds in their place: no
    statistics.method, every comparison judged, other intervals and marks."""
    for table in data["tables"]:
        table["rankings"] = {"abs_rel": {"best": "simple", "indistinguishable": [], "untested": []}}
        for row in table["rows"]:
            for cell in row["cells"].values():
                cell.update(ci=[0.0, 1.0], shown_ci=["0.000", "1.000"], same_as_best=True)
    data["claims"] = [{"name": r["name"], "metric": r["metric"], "better": r["better"], "than": r["than"],
                       "diff": r["diff"], "ci": [-1.0, 1.0], "p": 0.0002, "p_holm": 0.001, "verdict": "supported",
                       "n_seeds": 3, "table": r["table"], "better_display": r["better_display"],
                       "than_display": r["than_display"]} for r in data["claims"]]
    data["statistics"] = {"n_resamples": 10000, "bootstrap_seed": 0, "level": 0.95, "alpha": 0.05,
                          "correction": "holm", "n_comparisons": len(data["claims"])}
    return data


def test_rejudging_gives_what_building_from_the_runs_gives(built, tmp_path):
    spec_path, report_dir, readme = built
    fresh = _json(report_dir)
    rejudged_dir = tmp_path / "rejudged"
    shutil.copytree(report_dir, rejudged_dir)
    (rejudged_dir / "report.json").write_text(json.dumps(_as_the_earlier_method_left_it(_json(rejudged_dir))))
    assert main(["report", "--rejudge", str(rejudged_dir), str(spec_path), "--readme", str(readme)]) == 0
    again = _json(rejudged_dir)
    expected, got = _statistics_of(fresh), _statistics_of(again)
    assert got["cells"].keys() == expected["cells"].keys()
    for key, (ci, shown_ci, same, mark, shown) in expected["cells"].items():
        assert got["cells"][key][1:] == (shown_ci, same, mark, shown), key
        assert got["cells"][key][0] == (None if ci is None else pytest.approx(ci, rel=1e-9, abs=1e-12)), key
    assert got["rankings"] == expected["rankings"] and got["not_evaluated"] == expected["not_evaluated"]
    assert got["statistics"] == expected["statistics"]
    assert len(got["claims"]) == len(expected["claims"]) == 6
    for mine, theirs in zip(got["claims"], expected["claims"]):
        assert mine.keys() == theirs.keys()
        for key, value in theirs.items():
            if isinstance(value, float) or (isinstance(value, list) and value and isinstance(value[0], float)):
                assert mine[key] == pytest.approx(value, rel=1e-9, abs=1e-12), key
            else:
                assert mine[key] == value, key  # verdicts, seeds, seeds needed, n_frames, names
    assert {r["verdict"] for r in got["claims"] if r["primary"]} >= {"supported"}
    # the provenance is the original's, plus the rejudged record, which report.md and the README name
    fresh_prov, prov = fresh["provenance"], dict(again["provenance"])
    entry = prov.pop("rejudged")
    assert prov == fresh_prov
    assert (entry["method"], entry["from_generated"], entry["from_method"]) == (
        METHOD, fresh_prov["generated"], "the earlier hierarchical percentile bootstrap")
    assert entry["sweeps"][0]["name"] == "tiny" and entry["sweeps"][0]["spec_hash"] == load_sweep(spec_path).spec_hash
    sentence = (f"re-judged on {entry['date']} at commit {(entry['git']['commit'] or 'unknown')[:12]}")
    md = (rejudged_dir / "report.md").read_text()
    assert f"- **Re-judged**: {sentence}" in md
    assert (f"from the values recorded in the report generated at {fresh_prov['generated']} (judged then by the "
            "earlier hierarchical percentile bootstrap); the runs were not re-read") in md.replace("\\_", "_")
    # the rest of each file is what the build wrote
    rejudged_line = next(line for line in md.splitlines(keepends=True) if line.startswith("- **Re-judged**"))
    assert md.replace(rejudged_line, "") == (report_dir / "report.md").read_text()
    assert (rejudged_dir / "runs.csv").read_text() == (report_dir / "runs.csv").read_text()
    block = current_block(readme.read_text())
    assert block == results_block(again, "rejudged")
    assert f"softennet report --rejudge rejudged {entry['sweeps'][0]['path']} --readme README.md" in block
    assert f"It was {sentence}" in block


def test_the_readme_block_of_a_rejudged_report_is_a_function_of_its_report_json(built, tmp_path):
    spec_path, report_dir, readme = built
    rejudge_report(report_dir, [spec_path], readme=readme)
    data = _json(report_dir)
    block = current_block(readme.read_text())
    assert block == results_block(data, "report")
    assert f"softennet report --rejudge report {data['provenance']['rejudged']['sweeps'][0]['path']} " \
           f"--readme README.md" in block


def _files(report_dir: Path) -> dict:
    return {p.name: p.read_bytes() for p in report_dir.iterdir() if p.is_file()}


@pytest.mark.parametrize("change, message", [
    (lambda d: d["tables"][0]["rows"][1]["runs"].pop(2),
     r"table 'tiny', row 'soft': no run \w{12} of seed 2, which .*tiny.yaml declares \(the report has \w{12} "
     r"\(seed 0\), \w{12} \(seed 1\)\)"),
    (lambda d: d["tables"][0]["rows"].pop(2), r"table 'tiny' has no row 'simple', which .*tiny.yaml declares"),
    (lambda d: d["tables"][0]["rows"][0]["runs"].append(dict(d["tables"][0]["rows"][0]["runs"][0], id="f00f00f00f00",
                                                              seed=7)),
     r"table 'tiny', row 'depth': run f00f00f00f00 \(seed 7\) is not declared by .*tiny.yaml"),
    (lambda d: d["tables"][0].update(name="other"), r"no table of sweep 'tiny'"),
    (lambda d: d["provenance"]["sweeps"].append({"name": "table9"}),
     r"made from the sweeps tiny, table9; give each of their files \(missing: table9\)"),
    (lambda d: d["tables"][0]["rows"][1]["runs"][1]["metrics"].pop("abs_rel"),
     r"row 'soft' of table 'tiny': seeds \[1\] have no abs_rel in their recorded metrics, seeds \[0, 2\] do"),
])
def test_a_report_that_does_not_match_the_sweep_is_an_error_and_nothing_is_written(built, change, message):
    spec_path, report_dir, readme = built
    data = _json(report_dir)
    change(data)
    (report_dir / "report.json").write_text(json.dumps(data))
    before, readme_before = _files(report_dir), readme.read_text()
    with pytest.raises(UserError, match=message):
        rejudge_report(report_dir, [spec_path], readme=readme)
    assert _files(report_dir) == before and readme.read_text() == readme_before


def test_the_command_line_refuses_build_options_and_a_missing_report(built, tmp_path, capsys):
    spec_path, report_dir, _ = built
    assert main(["report", "--rejudge", str(report_dir), str(spec_path), "--store", "runs", "--no-figures"]) == 2
    assert "--rejudge rewrites a saved report from its report.json: --store, --no-figures do not apply" in \
        capsys.readouterr().err
    assert main(["report", "--rejudge", str(tmp_path / "nowhere"), str(spec_path)]) == 2
    assert "nowhere/report.json: cannot read the report" in capsys.readouterr().err
    assert main(["report", str(spec_path)]) == 2
    assert "give --out REPORT_DIR (or --rejudge REPORT_DIR" in capsys.readouterr().err


EARLIER_SPLIT = {"data.phantom.sequences": 9, "data.val_sequences": None, "data.test_sequences": None,
                 "data.max_eval_frames": 40}


def test_a_report_of_the_earlier_method_rejudges(tmp_path, monkeypatch):
    """A copy of reports/phantom-pseudo/report.json as the earlier bootstrap left it (one seed per row;
    every gap `supported`), with its figure files: under the seed-level method each primary
    comparison has too few seeds and the figures are embedded again."""
    old = json.loads(OLD_REPORT.read_text())
    assert "method" not in old["statistics"] and [r["verdict"] for r in old["claims"]].count("supported") == 4
    report_dir = tmp_path / "reports" / "phantom-pseudo"
    (report_dir / "figures").mkdir(parents=True)
    (report_dir / "report.json").write_text(OLD_REPORT.read_text())
    # the figure files it names (the committed report has been regenerated since): a distinct PNG each
    for i, record in enumerate(old["provenance"]["figures"]):
        Image.fromarray(np.full((4, 4, 3), 40 * i, dtype=np.uint8)).save(report_dir / "figures" / Path(record["file"]).name)
    monkeypatch.chdir(tmp_path)  # figures are recorded as the report's folder was named: reports/phantom-pseudo
    # the report's runs were trained on the earlier split (9 sequences, one test sequence): the --set
    # that gives the sweep those runs' ids again, and at seed 0 only (the sweep declares three seeds now)
    report = rejudge_report("reports/phantom-pseudo", [REPO / "sweeps" / "phantom" / "pseudo.yaml"],
                            options=SweepOptions(overrides=EARLIER_SPLIT, seeds=(0,)))
    data = _json(report_dir)
    assert data["statistics"]["method"] == METHOD and data["statistics"]["n_primary"] == 2
    assert [(r["metric"], r["verdict"], r["n_seeds"]) for r in data["claims"]] == [
        ("lumen_iou", "too few seeds", 1), ("mean_iou", None, 1), ("abs_rel", "too few seeds", 1),
        ("rmse", None, 1), ("a1", None, 1)]
    runs = {(row["label"], run["seed"]): run["metrics"] for row in old["tables"][0]["rows"] for run in row["runs"]}
    first = data["claims"][0]
    assert first["diff"] == runs["softennet_true", 0]["lumen_iou"] - runs["softennet_pseudo", 0]["lumen_iou"]
    assert first["ci"] == [None, None] and first["n_frames"] == 40
    main_table = data["tables"][0]
    assert all(c["ci"] is None for r in main_table["rows"] for c in r["cells"].values())  # one seed: no interval
    assert main_table["rankings"]["lumen_iou"] == {"best": "softennet_true", "indistinguishable": ["softennet_pseudo"],
                                                   "untested": []}
    assert data["tables"][1] == old["tables"][1]  # the pseudo-label table is not the method's
    assert data["provenance"]["figures"] == old["provenance"]["figures"]
    page = (report_dir / "report.html").read_text()
    assert len(report.figures) == 5
    for _, path in report.figures:
        assert base64.b64encode(path.read_bytes()).decode()[:200] in page
    assert "too few seeds" in (report_dir / "report.md").read_text()
    assert "made by the earlier method" not in (report_dir / "report.md").read_text()
    # re-judging again changes only the date, and still names the method the report was generated with
    first_entry = data["provenance"]["rejudged"]
    rejudge_report("reports/phantom-pseudo", [REPO / "sweeps" / "phantom" / "pseudo.yaml"],
                   options=SweepOptions(overrides=EARLIER_SPLIT, seeds=(0,)))
    again = _json(report_dir)
    assert again["provenance"]["rejudged"] == dict(first_entry, date=again["provenance"]["rejudged"]["date"])
    assert again["claims"] == data["claims"] and again["tables"] == data["tables"]
