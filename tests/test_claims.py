"""Declared claims in the report: verdicts recomputed from the runs' metrics_frames.csv (per-seed
paired differences, t intervals), Holm over the primary comparisons of the whole report, secondary
comparisons, runs without per-frame metrics, the Claims tables, report.json read back, and the
README results block (the committed one against the committed report)."""
from __future__ import annotations

import csv
import json
import math
import warnings
from pathlib import Path

import pytest

from softennet.report import html, latex, markdown
from softennet.report.aggregate import IncompleteRunsError
from softennet.report.build import build_report
from softennet.report.rawdata import table_dict, table_from_dict
from softennet.report.readme import BEGIN, END, current_block, results_block, update_readme
from softennet.report.run_frames import MissingFramesWarning
from scipy import stats as scipy_stats
from statsmodels.stats.multitest import multipletests

from softennet.report.verdicts import METHOD
from softennet.sweep.spec import load_sweep

REPO = Path(__file__).resolve().parents[1]

SPEC = """\
name: tiny
base: cpu
seeds: [0, 1, 2]
variants:
  - {label: base_depth, display: Baseline Depth, overrides: {model.tasks: [depth], model.pathway: none}}
  - {label: softennet, display: SoftEnNet}
  - {label: simple, display: Simple Pathways, overrides: {model.pathway: conv}}
report: {title: "Tiny", columns: [abs_rel, rmse, lumen_iou]}
claims:
  - {name: PAC beats simple pathways, better: softennet, than: simple, metrics: [abs_rel, lumen_iou]}
  - {name: simple beats PAC, better: simple, than: softennet, metrics: [abs_rel]}
  - {name: the pathways beat the depth baseline, better: [simple, softennet], than: base_depth, metrics: [rmse],
     margin: 0.05}
"""
# (label, seed) -> the run's table values; its frames spread around them (tests/conftest.py)
VALUES = {
    ("base_depth", 0): {"abs_rel": 0.300, "rmse": 1.20},
    ("base_depth", 1): {"abs_rel": 0.310, "rmse": 1.25},
    ("base_depth", 2): {"abs_rel": 0.305, "rmse": 1.22},
    ("softennet", 0): {"abs_rel": 0.200, "rmse": 0.90, "lumen_iou": 0.800},
    ("softennet", 1): {"abs_rel": 0.210, "rmse": 1.30, "lumen_iou": 0.815},
    ("softennet", 2): {"abs_rel": 0.205, "rmse": 1.00, "lumen_iou": 0.808},
    ("simple", 0): {"abs_rel": 0.300, "rmse": 1.00, "lumen_iou": 0.810},
    ("simple", 1): {"abs_rel": 0.320, "rmse": 1.10, "lumen_iou": 0.805},
    ("simple", 2): {"abs_rel": 0.300, "rmse": 1.05, "lumen_iou": 0.807},
}
SEEDS = (0, 1, 2)
N_FRAMES = 12


def _write_run(run_dir: Path, metrics: dict, write_frames, seed: int) -> None:
    """A finished run as the trainer leaves it: status.json, metrics.json and metrics_frames.csv."""
    run_dir.mkdir(parents=True)
    (run_dir / "status.json").write_text(json.dumps({"state": "done", "attempts": 1}))
    (run_dir / "metrics.json").write_text(json.dumps({**metrics, "n_frames": N_FRAMES}))
    write_frames(run_dir, metrics, seed=seed, n_frames=N_FRAMES)


@pytest.fixture
def store(tmp_path, write_frames):
    from softennet.fingerprint import run_fingerprint, write_run_fingerprint

    spec_path = tmp_path / "tiny.yaml"
    spec_path.write_text(SPEC)
    spec = load_sweep(spec_path)
    root = tmp_path / "runs"
    for i, v in enumerate(spec.variants):
        _write_run(root / v.id, VALUES[v.label, v.seed], write_frames, seed=i)
        write_run_fingerprint(root / v.id, run_fingerprint(v.config))  # trained by this code: not stale
    return spec_path, root, {(v.label, v.seed): v.id for v in spec.variants}


def _report(spec_paths, out, root, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("error", MissingFramesWarning)  # every run here has its frames
        return build_report(spec_paths, out, store=root, figures=False, **kw)


def _table_value_from_csv(path: Path, metric: str) -> float:
    """A run's table value by an explicit loop over its CSV rows (the reference)."""
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    if metric == "lumen_iou":
        tp, fp, fn = (sum(float(r[k]) for r in rows) for k in ("lumen_tp", "lumen_fp", "lumen_fn"))
        return tp / (tp + fp + fn)
    values = [float(r[metric]) for r in rows if r.get(metric)]
    return sum(values) / len(values)


def _t_by_hand(d):
    n, mean = len(d), sum(d) / len(d)
    se = math.sqrt(sum((x - mean) ** 2 for x in d) / (n - 1) / n)
    half = scipy_stats.t.ppf(0.975, n - 1) * se
    return mean, [mean - half, mean + half], 2 * scipy_stats.t.sf(abs(mean) / se, n - 1)


def _step_down_by_hand(primary):
    """The family's adjusted p of each difference test (docs/verdicts.md): all difference and TOST
    p-values sorted, each times the number of comparisons with a test at its place or later, running max."""
    tests = sorted([(r["p"], i) for i, r in enumerate(primary)]
                   + [(r["p_tost"], i) for i, r in enumerate(primary) if r["margin"] is not None])
    adjusted, running = {}, 0.0
    for place, (p, i) in enumerate(tests):
        running = max(running, min(1.0, len({j for _, j in tests[place:]}) * p))
        if (p, i) == (primary[i]["p"], i):
            adjusted[i] = running
    return [adjusted[i] for i in range(len(primary))]


def test_claim_diff_is_recomputed_from_the_runs_frames_with_a_t_interval(store, tmp_path):
    spec_path, root, ids = store
    report = _report([spec_path], tmp_path / "out", root)
    data = json.loads((tmp_path / "out" / "report.json").read_text())
    records = data["claims"]
    assert records == json.loads(json.dumps(report.claims["claims"]))
    assert [(r["name"], r["better"], r["than"], r["metric"], r["primary"]) for r in records] == [
        ("PAC beats simple pathways", "softennet", "simple", "abs_rel", True),
        ("PAC beats simple pathways", "softennet", "simple", "lumen_iou", False),
        ("simple beats PAC", "simple", "softennet", "abs_rel", True),
        ("the pathways beat the depth baseline", "simple", "base_depth", "rmse", True),
        ("the pathways beat the depth baseline", "softennet", "base_depth", "rmse", True)]
    for r in records:
        assert list(r)[:18] == ["name", "metric", "primary", "better", "than", "direction", "diff", "ci", "p",
                                "p_holm", "margin", "p_tost", "verdict", "n_seeds", "seeds", "per_seed",
                                "seeds_needed", "sd"]
        d = [_table_value_from_csv(root / ids[r["better"], s] / "metrics_frames.csv", r["metric"])
             - _table_value_from_csv(root / ids[r["than"], s] / "metrics_frames.csv", r["metric"]) for s in SEEDS]
        mean, ci, p = _t_by_hand(d)
        assert r["per_seed"] == pytest.approx(d, abs=1e-6) and r["diff"] == pytest.approx(mean, abs=1e-6)
        assert r["ci"] == pytest.approx(ci, abs=1e-6) and r["p"] == pytest.approx(p, rel=1e-4)
        assert (r["n_seeds"], r["n_frames"], r["seeds"], r["table"]) == (3, N_FRAMES, [0, 1, 2], "tiny")
    verdicts = {(r["name"], r["metric"], r["better"]): r["verdict"] for r in records}
    assert verdicts == {("PAC beats simple pathways", "abs_rel", "softennet"): "supported",  # 0.1 lower on every seed
                        ("PAC beats simple pathways", "lumen_iou", "softennet"): None,  # secondary
                        ("simple beats PAC", "abs_rel", "simple"): "contradicted",
                        ("the pathways beat the depth baseline", "rmse", "simple"): "supported",
                        ("the pathways beat the depth baseline", "rmse", "softennet"): "inconclusive"}
    primary = [r for r in records if r["primary"]]
    assert [r["p_holm"] for r in primary] == pytest.approx(_step_down_by_hand(primary))
    no_margin = [r for r in primary if r["margin"] is None]  # alone they would be plain Holm
    assert _step_down_by_hand(no_margin) == pytest.approx(list(multipletests([r["p"] for r in no_margin],
                                                                             method="holm")[1]))
    # one seed much better, the others a little: an interval spanning 0, and the seeds it would take
    soft_rmse = records[4]
    assert soft_rmse["ci"][0] < 0 < soft_rmse["ci"][1] and soft_rmse["margin"] == 0.05
    assert isinstance(soft_rmse["seeds_needed"], int) or soft_rmse["seeds_needed"] is None
    assert soft_rmse["p_tost"] is not None and records[0]["p_tost"] is None  # no margin on that claim
    st = data["statistics"]
    assert (st["method"], st["n_primary"], st["n_secondary"], st["alpha"]) == (METHOD, 4, 1, 0.05)
    assert data["claims_not_evaluated"] == []


def test_holm_runs_over_the_primary_comparisons_of_the_report(store, tmp_path):
    spec_path, root, ids = store
    other = tmp_path / "other.yaml"  # a second sweep over the same runs, under other labels
    other.write_text(SPEC.replace("name: tiny", "name: tiny2").replace("label: simple,", "label: conv,")
                     .replace("than: simple,", "than: conv,").replace("better: simple,", "better: conv,")
                     .replace("[simple, softennet]", "[conv, softennet]"))
    alone = _report([spec_path], tmp_path / "one", root).claims["claims"]
    both = _report([spec_path, other], tmp_path / "two", root).claims["claims"]
    assert len(both) == 10 and [r["table"] for r in both] == ["tiny"] * 5 + ["tiny2"] * 5
    primary = [r for r in both if r["primary"]]
    assert len(primary) == 8
    assert [r["p_holm"] for r in primary] == pytest.approx(_step_down_by_hand(primary))
    # the same comparisons, the same numbers: only the correction changes
    assert [(r["diff"], r["ci"], r["p"]) for r in both[:5]] == [(r["diff"], r["ci"], r["p"]) for r in alone]
    assert [r["diff"] for r in both[5:]] == [r["diff"] for r in alone]
    assert {r["better"] for r in both[5:]} == {"softennet", "conv"}
    assert all(b["p_holm"] >= a["p_holm"] for a, b in zip(alone, both) if a["primary"])
    assert [r["p"] for r in both if not r["primary"]] == [alone[1]["p"]] * 2  # secondary: uncorrected


def test_claims_section_takes_the_family_level(store, tmp_path):
    from softennet.report.claims import claims_section, metrics_of
    from softennet.report.run_frames import collect_table_frames

    spec_path, root, _ = store
    report = _report([spec_path], tmp_path / "out", root)
    spec = load_sweep(spec_path)
    dirs = {v.id: root / v.id for v in spec.variants}
    values = [collect_table_frames(report.tables[0], dirs, {}).values(metrics_of(spec, report.tables[0]))]
    strict = claims_section([spec], report.tables, values, alpha=1e-9)
    assert strict["statistics"]["alpha"] == 1e-9
    assert [r["verdict"] for r in strict["claims"] if r["primary"]] == ["inconclusive"] * 4
    assert [r["p"] for r in strict["claims"]] == [r["p"] for r in report.claims["claims"]]


def test_a_run_without_frames_is_named_and_its_claims_are_not_evaluated(store, tmp_path):
    spec_path, root, ids = store
    (root / ids["simple", 1] / "metrics_frames.csv").unlink()
    with pytest.warns(MissingFramesWarning, match=rf"tiny: Simple Pathways: no per-frame test metrics "
                                                  rf"\(metrics_frames.csv\) in seed 1 \(run {ids['simple', 1]}\)"):
        report = build_report([spec_path], tmp_path / "out", store=root, figures=False)
    skipped = report.claims["claims_not_evaluated"]
    assert [(r["name"], r["better"], r["than"], r["metric"]) for r in skipped] == [
        ("PAC beats simple pathways", "softennet", "simple", "abs_rel"),
        ("PAC beats simple pathways", "softennet", "simple", "lumen_iou"),
        ("simple beats PAC", "simple", "softennet", "abs_rel"),
        ("the pathways beat the depth baseline", "simple", "base_depth", "rmse")]
    assert all(ids["simple", 1] in r["reason"] for r in skipped)
    assert [r["better"] for r in report.claims["claims"]] == ["softennet"]  # the one comparison left
    assert report.claims["statistics"]["n_comparisons"] == 1 and report.claims["statistics"]["n_primary"] == 1
    assert [r["primary"] for r in skipped] == [True, False, True, True]
    row = next(r for r in report.tables[0].rows if r.label == "simple")
    assert all(c.ci is None and not c.same_as_best for c in row.cells.values())  # keeps mean ± std only
    assert report.tables[0].rankings == {}  # a ranked row the statistics cannot see: no marks
    md = (tmp_path / "out" / "report.md").read_text()
    assert "not evaluated: no metrics\\_frames.csv in seed 1" in md and ids["simple", 1] in md
    with pytest.raises(IncompleteRunsError, match=ids["simple", 1]):
        build_report([spec_path], tmp_path / "strict", store=root, figures=False, strict=True)
    assert not (tmp_path / "strict").exists()


def test_stale_frames_that_disagree_with_metrics_json_are_a_warning(store, tmp_path):
    spec_path, root, ids = store
    path = root / ids["softennet", 0] / "metrics.json"
    path.write_text(json.dumps({**VALUES["softennet", 0], "abs_rel": 0.25}))
    with pytest.warns(MissingFramesWarning, match=rf"seed 0 \(run {ids['softennet', 0]}\): abs_rel is 0.25 in "
                                                  r"metrics.json but 0.(2|19)\d* from metrics_frames.csv"):
        build_report([spec_path], tmp_path / "out", store=root, figures=False)


def test_the_claims_table_in_every_format(store, tmp_path):
    spec_path, root, ids = store
    report = _report([spec_path], tmp_path / "out", root)
    first, secondary, open_ = (report.claims["claims"][i] for i in (0, 1, 4))
    diff, (low, high) = f"{first['diff']:+.4f}", (f"{v:+.4f}" for v in first["ci"])
    needed = "> 50" if open_["seeds_needed"] is None else str(open_["seeds_needed"])
    md = (tmp_path / "out" / "report.md").read_text()
    assert "## Claims" in md and "5 comparisons: 2 supported, 1 contradicted, 1 inconclusive, 1 secondary." in md
    assert (f"| PAC beats simple pathways | tiny | SoftEnNet | Simple Pathways | Abs Rel ↓ | primary | {diff} | "
            f"[{low}, {high}] | {first['p']:.2g} | {first['p_holm']:.2g} | - | 3 | - | supported |") in md
    assert (f"|  |  | SoftEnNet | Simple Pathways | Lumen IoU ↑ | secondary | {secondary['diff']:+.4f} | "
            f"[{secondary['ci'][0]:+.4f}, {secondary['ci'][1]:+.4f}] | {secondary['p']:.2g} | - | - | 3 | - | - |") in md
    assert f"| ±0.05 | 3 | {needed} | inconclusive |" in md
    assert "| | | Simple Pathways | Baseline Depth | RMSE ↓ |" not in md  # the name is once per claim
    assert "step-down over the 4 primary comparisons of this report" in md
    tex = (tmp_path / "out" / "tables.tex").read_text()
    assert r"\caption{Claims of tiny: seed-level paired t verdicts}" in tex
    assert f"PAC beats simple pathways & SoftEnNet & Simple Pathways & Abs Rel $\\downarrow$ & primary & {diff} & " in tex
    assert " & SoftEnNet & Simple Pathways & Lumen IoU $\\uparrow$ & secondary & " in tex
    assert r"\begin{tabular}{lllllrrrrrrrl}" in tex
    assert r"p (Holm) $\leq$ 0.05" in tex and r"$\pm$0.05 & 3 & " in tex and "≤" not in tex
    page = (tmp_path / "out" / "report.html").read_text()
    assert '<h2 id="claims">Claims</h2>' in page and '<td class="supported">supported</td>' in page
    assert '<td class="secondary">secondary</td>' in page and '<td class="inconclusive">inconclusive</td>' in page
    assert f'<td class="num">[{low}, {high}]</td>' in page


def test_too_few_seeds_is_the_verdict_below_three_in_every_format(store, tmp_path):
    spec_path, root, _ = store
    two = tmp_path / "two.yaml"
    two.write_text(SPEC.replace("seeds: [0, 1, 2]", "seeds: [0, 1]"))
    report = _report([two], tmp_path / "out", root, readme=None)
    primary = [r for r in report.claims["claims"] if r["primary"]]
    assert [r["verdict"] for r in primary] == ["too few seeds"] * 4
    assert all(r["p_holm"] is None and r["seeds_needed"] is None and r["n_seeds"] == 2 for r in primary)
    md = (tmp_path / "out" / "report.md").read_text()
    assert "4 too few seeds, 1 secondary" in md and "| too few seeds |" in md
    assert '<td class="too-few-seeds">too few seeds</td>' in (tmp_path / "out" / "report.html").read_text()
    block = results_block(json.loads(report.files["json"].read_text()), "reports/two")
    assert block.count("| 2 | too few seeds | - |") == 4


def test_a_report_without_claims_has_no_claims_section(store, tmp_path):
    spec_path, root, _ = store
    bare = tmp_path / "bare.yaml"
    bare.write_text(SPEC.split("claims:")[0])
    report = _report([bare], tmp_path / "out", root)
    assert report.claims["claims"] == [] and "Claims" not in (tmp_path / "out" / "report.md").read_text()
    assert "No claims are declared" in markdown.render_claims(report.claims)
    assert latex.render_claims(report.claims) == "" and "No claims are declared" in html.claims_html(report.claims)


def test_a_table_read_back_from_report_json_renders_the_same(store, tmp_path):
    spec_path, root, _ = store
    report = _report([spec_path], tmp_path / "out", root)
    table = report.tables[0]
    assert any(c.ci is not None for r in table.rows for c in r.cells.values())
    back = table_from_dict(json.loads(json.dumps(table_dict(table))))
    assert markdown.render_table(back) == markdown.render_table(table)
    assert latex.render_table(back) == latex.render_table(table)
    assert html.table_html(back) == html.table_html(table)


# ---------------------------------------------------------------------------------------------
# the README block


def test_readme_block_is_rewritten_between_the_markers_only(store, tmp_path):
    spec_path, root, _ = store
    readme = tmp_path / "README.md"
    readme.write_text(f"# Title\n\nabove\n\n{BEGIN}\nhand-written verdicts\n{END}\n\nbelow\n")
    report = _report([spec_path], tmp_path / "reports" / "tiny", root, readme=readme)
    text = readme.read_text()
    assert text.startswith(f"# Title\n\nabove\n\n{BEGIN}\n") and text.endswith(f"{END}\n\nbelow\n")
    assert "hand-written verdicts" not in text
    block = current_block(text)
    data = json.loads(report.files["json"].read_text())
    assert block == results_block(data, "reports/tiny")  # a pure function of report.json
    assert f"softennet report {spec_path} --out reports/tiny --readme README.md" in block
    assert "**Phantom results**" in block and "not UCL 2019 results" in block
    assert "5 comparisons: 2 supported, 1 contradicted, 1 inconclusive, 1 secondary. The primary ones:" in block
    first, open_ = data["claims"][0], data["claims"][4]
    assert (f"| PAC beats simple pathways | tiny | SoftEnNet | Simple Pathways | Abs Rel ↓ | {first['diff']:+.4f} | "
            f"[{first['ci'][0]:+.4f}, {first['ci'][1]:+.4f}] | 3 | supported | - |") in block
    needed = "> 50" if open_["seeds_needed"] is None else str(open_["seeds_needed"])
    assert block.count(f"| 3 | inconclusive | {needed} |") == 1  # the primary summary: seeds and seeds needed
    for record in data["claims"]:  # the primary comparisons with their CI; the secondary ones in report.md only
        if record["primary"]:
            assert f"[{record['ci'][0]:+.4f}, {record['ci'][1]:+.4f}]" in block
    assert "`reports/tiny/report.md`, section Claims" in block
    assert "### Tiny" in block and "**0.205 ± 0.005**<br><sub>[" in block  # the table, with its CIs
    update_readme(readme, report.files["json"])
    assert readme.read_text() == text  # regenerating changes nothing


def test_readme_without_markers_is_refused_before_anything_is_written(store, tmp_path):
    spec_path, root, _ = store
    readme = tmp_path / "README.md"
    readme.write_text("# no markers\n")
    with pytest.raises(Exception, match=r"README\.md: expected one <!-- softennet:results:begin --> line"):
        build_report([spec_path], tmp_path / "out", store=root, figures=False, readme=readme)
    assert not (tmp_path / "out").exists() and readme.read_text() == "# no markers\n"


def _committed_report() -> dict:
    return json.loads((REPO / "reports" / "phantom-cpu" / "report.json").read_text())


def test_committed_readme_block_is_what_the_committed_report_produces():
    """The README's results come from reports/phantom-cpu/report.json, never by hand: regenerate with
    the command the block names (`softennet report ... --readme README.md`, or `softennet report
    --rejudge reports/phantom-cpu ... --readme README.md` for a re-judged report) after a new report."""
    report = _committed_report()
    method = (report.get("statistics") or {}).get("method")
    if method != METHOD:
        made_by = method or "the hierarchical bootstrap"
        pytest.skip(f"reports/phantom-cpu/report.json was made by an earlier verdict method ({made_by}, not "
                    f"{METHOD!r}): re-judge it (`softennet report --rejudge reports/phantom-cpu "
                    "sweeps/phantom/table{1,2,3}.yaml --set ... --readme README.md`, the --set of reports/phantom-cpu/TRAINING.md) "
                    "or regenerate it from its runs")
    committed = current_block((REPO / "README.md").read_text(), "README.md")
    how = ("softennet report --rejudge reports/phantom-cpu SPECS --readme README.md"
           if report["provenance"].get("rejudged") else "softennet report SPECS --out reports/phantom-cpu --readme README.md")
    assert committed == results_block(report, "reports/phantom-cpu"), (
        f"README.md's results block differs from reports/phantom-cpu/report.json: run `{how}` with "
        "SPECS sweeps/phantom/table1.yaml sweeps/phantom/table2.yaml sweeps/phantom/table3.yaml")
    if report["provenance"].get("rejudged"):
        assert "the runs were not re-read" in committed and "softennet report --rejudge reports/phantom-cpu" in committed
    assert "Table I" in committed and "not UCL 2019" in committed
    for record in report.get("claims", []):
        if record["primary"]:
            assert f"[{record['ci'][0]:+.4f}, {record['ci'][1]:+.4f}]" in committed
        assert not math.isnan(record["diff"])
        if record["primary"]:
            assert record["verdict"] != "too few seeds" or record["n_seeds"] < 3


def test_a_verdict_of_the_until_decided_procedure_says_at_which_seed_count_it_was_decided():
    """After ``sweep run --until-decided``, each decided primary comparison reads "VERDICT at k seeds"
    in every format and in the README block, whose legend names the rule and its looks file."""
    report = json.loads(json.dumps(_committed_report()))
    record = next(r for r in report["claims"] if r["primary"])
    record.update(verdict="equivalent", decided_at=6, sequential_verdict="equivalent", seeds_needed=None)
    report["statistics"]["sequential"] = [{"file": ".sequential/x.json", "rule": "obrien-fleming", "max_seeds": 10}]
    texts = {"md": markdown.render_claims(report), "html": html.claims_html(report),
             "tex": latex.render_claims(report), "readme": results_block(report, "reports/phantom-cpu")}
    for name, text in texts.items():
        assert "equivalent at 6 seeds" in text, name
    assert '<td class="equivalent">equivalent at 6 seeds</td>' in texts["html"]
    for name in ("md", "html", "readme"):
        assert "O'Brien-Fleming-type alpha spending, up to 10 seeds" in texts[name].replace("&#x27;", "'"), name
        assert ".sequential/x.json" in texts[name], name
    del report["statistics"]["sequential"]
    assert "until-decided" not in markdown.render_claims(report)


def test_a_report_of_the_earlier_method_still_renders_and_says_so():
    """A report.json of the earlier bootstrap method (reports/phantom-pseudo's, as it was committed
    then): the README block is still made from it (every record judged, as it was), with a legend
    saying the method is the earlier one."""
    report = json.loads((REPO / "tests" / "data" / "phantom_pseudo_old_method_report.json").read_text())
    assert "method" not in report["statistics"]
    block = results_block(report, "reports/phantom-pseudo")
    verdicts = [r["verdict"] for r in report["claims"]]
    assert f"{len(verdicts)} comparisons: {verdicts.count('supported')} supported, 1 inconclusive" in block
    assert "made by the earlier method" in block and "regenerate the report" in block
    assert block.count(" | 1 | ") >= len(report["claims"])


# ---------------------------------------------------------------------------------------------
# end to end: the smoke sweep at two seeds with a claim, trained and reported (too few seeds to judge)


@pytest.mark.slow
def test_smoke_sweep_with_two_seeds_and_a_claim_runs_and_reports(tmp_path):
    """The issue's check: two seeds of two smoke rows, one claim, recomputed from the CSVs."""
    import yaml

    from softennet.cli import main

    smoke = yaml.safe_load((REPO / "sweeps" / "smoke.yaml").read_text())
    smoke.update(name="smoke-claims", seeds=[0, 1], store=str(tmp_path / "runs"),
                 variants=[v for v in smoke["variants"] if v["label"] in ("softennet", "simple_pathways")],
                 claims=[{"name": "PAC beats simple pathways", "better": "softennet", "than": "simple_pathways",
                          "metrics": ["abs_rel", "lumen_iou"]}])
    spec_path = tmp_path / "smoke-claims.yaml"
    spec_path.write_text(yaml.safe_dump(smoke, sort_keys=False))
    assert main(["sweep", "run", str(spec_path), "--executor", "inline", "--quiet"]) == 0
    spec = load_sweep(spec_path)
    run_dirs = {(v.label, v.seed): tmp_path / "runs" / v.id for v in spec.variants}
    assert all((d / "metrics_frames.csv").is_file() for d in run_dirs.values())
    # a finished run without its table (trained before the trainer wrote one) gets it from the report
    # by re-evaluating its final checkpoint: the same bytes as the trainer's
    lost = run_dirs["softennet", 1] / "metrics_frames.csv"
    written = lost.read_bytes()
    lost.unlink()
    out = tmp_path / "report"
    assert main(["report", str(spec_path), "--out", str(out), "--no-figures", "--strict"]) == 0
    assert lost.read_bytes() == written
    records = json.loads((out / "report.json").read_text())["claims"]
    assert [(r["metric"], r["n_seeds"], r["primary"]) for r in records] == [("abs_rel", 2, True),
                                                                          ("lumen_iou", 2, False)]
    for r in records:
        expected = sum(_table_value_from_csv(run_dirs["softennet", s] / "metrics_frames.csv", r["metric"])
                       - _table_value_from_csv(run_dirs["simple_pathways", s] / "metrics_frames.csv", r["metric"])
                       for s in (0, 1)) / 2
        assert r["diff"] == pytest.approx(expected, abs=1e-6)
        assert r["ci"][0] <= r["diff"] <= r["ci"][1]
    assert [r["verdict"] for r in records] == ["too few seeds", None]  # two seeds: never judged
    assert "## Claims" in (out / "report.md").read_text()
