"""Reports: known metrics -> exact Markdown / LaTeX, ranks, mean ± std, missing runs, all formats."""
from __future__ import annotations

import csv
import io
import json
import math
import random
import statistics
from decimal import Decimal
from pathlib import Path

import pytest

from softennet.report import latex, markdown
from softennet.report.aggregate import (IncompleteRunsError, MissingRunWarning, RunResult, aggregate_table,
                                        check_strict, rank_cells, sample_std, Cell, format_value)

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _run(label, display, seed, state, **metrics):
    detail = "NonFiniteLossError: loss term 'total' is not finite" if state == "failed" else ""
    return RunResult(label, display, seed, f"{label[:4]}{seed}", state, metrics or None, detail=detail)


RUNS = [
    _run("base_depth", "Baseline Depth", 0, "done", abs_rel=0.200, a1=0.700),
    _run("base_depth", "Baseline Depth", 1, "done", abs_rel=0.220, a1=0.720),
    _run("base_lumen", "Baseline Lumen", 0, "done", lumen_iou=0.900),
    _run("base_lumen", "Baseline Lumen", 1, "done", lumen_iou=0.910),
    # lumen 0.9311 and 0.9310 both display 0.931: a tie on the shown value, both bold
    _run("simple", "Simple Pathways", 0, "done", abs_rel=0.1504, a1=0.8101, lumen_iou=0.9312),
    _run("simple", "Simple Pathways", 1, "done", abs_rel=0.1500, a1=0.8099, lumen_iou=0.9310),
    _run("softennet", "SoftEnNet", 0, "done", abs_rel=0.1454, a1=0.8200, lumen_iou=0.9314),
    _run("softennet", "SoftEnNet", 1, "done", abs_rel=0.1446, a1=0.8220, lumen_iou=0.9306),
    _run("l2d", "L->D only", 0, "done", abs_rel=0.300, a1=0.600, lumen_iou=0.800),
    _run("l2d", "L->D only", 1, "pending"),
    _run("no_clip", "No clip", 0, "failed"),
    _run("no_clip", "No clip", 1, "missing"),
]
REFERENCE = {"caption": "paper", "rows": [
    {"name": "SfMLearner", "quoted": True, "abs_rel": 0.451, "a1": 0.366},
    # equal to our best abs_rel: must stay unmarked (quoted rows are never ranked)
    {"name": "SoftEnNet", "abs_rel": 0.145, "a1": 0.823, "lumen_iou": 0.931}]}


def _table():
    return aggregate_table("table1", RUNS, ["abs_rel", "a1", "lumen_iou"], title="Table I", caption="Known metrics.",
                           data_label="phantom", reference=REFERENCE, reference_key="table1")


EXPECTED_MD = """\
### Table I

Known metrics.

| Model | Data | n | Abs Rel ↓ | δ<1.25 ↑ | Lumen IoU ↑ |
|:--|:--|--:|--:|--:|--:|
| Baseline Depth | phantom | 2 | 0.210 ± 0.014 | 0.710 ± 0.014 | - |
| Baseline Lumen | phantom | 2 | - | - | <ins>0.905 ± 0.007</ins> |
| Simple Pathways | phantom | 2 | <ins>0.150 ± 0.000</ins> | <ins>0.810 ± 0.000</ins> | **0.931 ± 0.000** |
| SoftEnNet | phantom | 2 | **0.145 ± 0.001** | **0.821 ± 0.001** | **0.931 ± 0.001** |
| L->D only¹ | phantom | 1/2 | 0.300 | 0.600 | 0.800 |
| No clip² | phantom | 0/2 | - | - | - |
| SfMLearner (paper‡) | UCL 2019, quoted |  | 0.451 | 0.366 | - |
| SoftEnNet (paper) | UCL 2019, quoted |  | 0.145 | 0.823 | 0.931 |

¹ 1 of 2 seeds finished, the values are over those: seed 1 (run l2d1) is pending  
² no finished run: seed 0 (run no\\_c0) failed (NonFiniteLossError: loss term 'total' is not finite); \
seed 1 (run no\\_c1) has no run in the store  
Values are the mean ± sample standard deviation (n − 1) over n seeds, rounded to 3 decimals. \
Best of our runs in bold, second best underlined, ranked on the shown (rounded) values, so equal values share \
the mark. Rows marked (paper) are quoted from the SoftEnNet paper (Table I), measured there on UCL 2019 \
synthetic data, not on our data, and are not ranked. ‡ the paper itself quotes this row from another \
publication. - : not applicable or not available.
"""

EXPECTED_TEX = r"""\begin{table}[t]
\centering
\caption{Table I. Known metrics.}
\label{tab:table1}
\begin{tabular}{llrrrr}
\toprule
 &  &  & \multicolumn{2}{c}{Depth} & \multicolumn{1}{c}{Semantic} \\
\cmidrule(lr){4-5} \cmidrule(lr){6-6}
Model & Data & n & Abs Rel $\downarrow$ & $\delta<1.25$ $\uparrow$ & Lumen IoU $\uparrow$ \\
\midrule
Baseline Depth & phantom & 2 & 0.210\,$\pm$\,0.014 & 0.710\,$\pm$\,0.014 & - \\
Baseline Lumen & phantom & 2 & - & - & \underline{0.905\,$\pm$\,0.007} \\
Simple Pathways & phantom & 2 & \underline{0.150\,$\pm$\,0.000} & \underline{0.810\,$\pm$\,0.000} & \textbf{0.931\,$\pm$\,0.000} \\
SoftEnNet & phantom & 2 & \textbf{0.145\,$\pm$\,0.001} & \textbf{0.821\,$\pm$\,0.001} & \textbf{0.931\,$\pm$\,0.001} \\
L-\textgreater{}D only\textsuperscript{1} & phantom & 1/2 & 0.300 & 0.600 & 0.800 \\
No clip\textsuperscript{2} & phantom & 0/2 & - & - & - \\
\midrule
\multicolumn{6}{l}{\textit{Quoted from the paper (UCL 2019 synthetic data), not ranked}} \\
SfMLearner\textsuperscript{\ddag} & UCL 2019 &  & 0.451 & 0.366 & - \\
SoftEnNet & UCL 2019 &  & 0.145 & 0.823 & 0.931 \\
\bottomrule
\end{tabular}
\par\smallskip
{\footnotesize \textsuperscript{1}~1 of 2 seeds finished, the values are over those: seed 1 (run l2d1) is pending \\
\textsuperscript{2}~no finished run: seed 0 (run no\_c0) failed (NonFiniteLossError: loss term 'total' is not finite); seed 1 (run no\_c1) has no run in the store \\
\textsuperscript{\ddag}~quoted by the paper from another publication. \\
Mean $\pm$ sample std over n seeds, rounded to 3 decimals; best of our runs in bold, second underlined (ranked on the rounded values); - : not applicable or not available.}
\end{table}
"""


def test_markdown_matches_expected_text():
    assert markdown.render_table(_table()) == EXPECTED_MD


def test_latex_matches_expected_text():
    assert latex.render_table(_table()) == EXPECTED_TEX


def test_mean_and_std_against_statistics_module():
    t = _table()
    row = next(r for r in t.rows if r.label == "softennet")
    for key in ("abs_rel", "a1", "lumen_iou"):
        values = [r.metrics[key] for r in RUNS if r.label == "softennet"]
        assert row.cells[key].mean == pytest.approx(statistics.mean(values), abs=1e-15)
        assert row.cells[key].std == pytest.approx(statistics.stdev(values), abs=1e-15)
        assert row.cells[key].n == 2
    assert sample_std([1.0]) is None
    assert sample_std([1.0, 2.0, 4.0]) == pytest.approx(statistics.stdev([1.0, 2.0, 4.0]))


def test_single_seed_table_has_no_n_column_and_no_std():
    runs = [_run("a", "A", 0, "done", rmse=0.5), _run("b", "B", 0, "done", rmse=0.6)]
    md = markdown.render_table(aggregate_table("t", runs, ["rmse"], data_label="phantom"))
    assert "| Model | Data | RMSE ↓ |" in md
    assert "| A | phantom | **0.500** |" in md and "| B | phantom | <ins>0.600</ins> |" in md
    assert "±" not in md.split("\n\n")[1]


def _marks_by_counting(texts: list, direction: str) -> list:
    """Reference ranking: a cell is best when no distinct shown value beats it, second when exactly one does."""
    shown = [t for t in texts if t is not None]
    out = []
    for t in texts:
        if t is None or len(shown) < 2:
            out.append(None)
            continue
        better = set()
        for other in shown:
            if (Decimal(other) < Decimal(t)) if direction == "min" else (Decimal(other) > Decimal(t)):
                better.add(Decimal(other))
        out.append({0: "best", 1: "second"}.get(len(better)))
    return out


@pytest.mark.parametrize("direction", ["min", "max"])
def test_rank_matches_counting_reference(direction):
    rng = random.Random(7)
    for _ in range(200):
        n = rng.randint(1, 6)
        values = [None if rng.random() < 0.2 else round(rng.uniform(0, 0.01), 4) for _ in range(n)]
        cells = [Cell() if v is None else Cell(mean=v, text=format_value(v)) for v in values]
        rank_cells(cells, direction)
        assert [c.mark for c in cells] == _marks_by_counting([c.text for c in cells], direction)


def test_format_value_rounds_to_three_decimals():
    assert format_value(0.14549) == "0.145" and format_value(0.1456) == "0.146"
    assert format_value(-0.0001) == "0.000" and format_value(2.0) == "2.000"
    assert format_value(math.nan) == "nan"


def test_unknown_column_and_duplicate_seed_are_user_errors():
    from softennet.errors import UserError

    with pytest.raises(UserError, match="unknown metric 'rmse_lg'"):
        aggregate_table("t", RUNS, ["rmse_lg"])
    with pytest.raises(UserError, match="seed listed twice"):
        aggregate_table("t", [_run("a", "A", 0, "done", rmse=1.0)] * 2, ["rmse"])


def test_strict_lists_every_incomplete_run():
    t = _table()
    assert len(t.warnings) == 2 and len(t.incomplete) == 3
    with pytest.raises(IncompleteRunsError, match=r"(?s)L->D only.*l2d1.*pending.*No clip.*no_c0.*failed"):
        check_strict([t])


def test_paper_reference_rows_load_from_package_data():
    from softennet.report.build import load_reference

    ref = load_reference()
    t = aggregate_table("t", RUNS[:2], ref["table1"]["columns"], reference=ref["table1"], reference_key="table1")
    names = [r.name for r in t.reference_rows]
    assert names[0] == "SfMLearner" and names[-1] == "SoftEnNet" and len(names) == 11
    soft = t.reference_rows[-1]
    assert soft.cells["rmse"].text == "0.650" and not soft.quoted_other and t.reference_rows[0].quoted_other
    assert all(c.mark is None for r in t.reference_rows for c in r.cells.values())


def test_phantom_is_labelled_phantom_never_ucl():
    from softennet.config import load_config
    from softennet.report.provenance import describe_data

    short, long = describe_data(load_config("cpu").data)
    assert short == "phantom"
    assert "seed 0" in long and "9 sequences x 60 frames" in long and "not UCL 2019" in long
    assert describe_data({"dataset": "ucl2019", "height": 256, "width": 256})[0] == "UCL 2019"


# ---------------------------------------------------------------------------------------------
# a run store on disk -> every format

SPEC = """\
name: tiny-table1
base: cpu
seeds: [0, 1]
variants:
  - {label: base_depth, display: Baseline Depth, paper_row: Baseline Depth,
     overrides: {model.tasks: [depth], model.pathway: none}}
  - {label: softennet, display: SoftEnNet, paper_row: SoftEnNet}
  - {label: simple, display: Simple Pathways, paper_row: Simple Pathways, overrides: {model.pathway: conv}}
report: {title: "Table I (test)", columns: [abs_rel, rmse, a1, lumen_iou], reference: table1}
"""

METRICS = {
    ("base_depth", 0): {"abs_rel": 0.31, "rmse": 1.20, "a1": 0.50},
    ("base_depth", 1): {"abs_rel": 0.33, "rmse": 1.30, "a1": 0.52},
    ("softennet", 0): {"abs_rel": 0.21, "rmse": 0.90, "a1": 0.61, "lumen_iou": 0.80},
    ("softennet", 1): {"abs_rel": 0.23, "rmse": 0.80, "a1": 0.63, "lumen_iou": 0.82},
    ("simple", 0): {"abs_rel": 0.25, "rmse": 1.00, "a1": 0.58, "lumen_iou": 0.79},
}


def _write_run(run_dir: Path, state: str, metrics: dict | None, tasks) -> None:
    run_dir.mkdir(parents=True)
    status = {"state": state, "attempts": 1}
    if state == "failed":
        status["error"] = "Traceback...\nRuntimeError: out of memory"
    (run_dir / "status.json").write_text(json.dumps(status))
    (run_dir / "env.json").write_text(json.dumps({"git": {"commit": "abc123def456", "dirty": False},
                                                  "device": "cpu", "host": "testhost",
                                                  "precision": {"name": "bf16", "requested": "auto",
                                                                "reason": "auto: the CPU has native bfloat16"},
                                                  "compile": {"enabled": True, "requested": "on",
                                                              "reason": "asked for"}}))
    lines = []
    for step in range(1, 6):
        line = {"kind": "train", "epoch": step // 3, "step": step, "alpha": 1e-4 * 10 ** (step // 3),
                "lr": 3e-4, "total": 1.0 / step, "photometric": 0.5 / step}
        if "depth" in tasks and "lumen" in tasks:
            line.update(g1=1.0 + 0.01 * step, g2=1.0 - 0.01 * step, depth=0.6 / step, lumen=0.4 / step)
        lines.append(json.dumps(line))
    lines.append(json.dumps({"kind": "val", "epoch": 0, "step": 5, "abs_rel": 0.3, "a1": 0.5}))
    (run_dir / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    if metrics is not None:
        (run_dir / "metrics.json").write_text(json.dumps({**metrics, "n_frames": 10}))


@pytest.fixture
def store(tmp_path, write_frames):
    """A store of the tiny sweep: finished runs with metrics.json and the per-frame metrics that
    give its values, and one failed run."""
    from softennet.fingerprint import run_fingerprint, write_run_fingerprint
    from softennet.sweep.spec import load_sweep

    spec_path = tmp_path / "tiny.yaml"
    spec_path.write_text(SPEC)
    root = tmp_path / "runs"
    spec = load_sweep(spec_path)
    ids = {}
    for i, v in enumerate(spec.variants):
        ids[(v.label, v.seed)] = v.id
        metrics = METRICS.get((v.label, v.seed))
        _write_run(root / v.id, "done" if metrics else "failed", metrics, v.config.model.tasks)
        if metrics:
            write_frames(root / v.id, metrics, seed=i)
        write_run_fingerprint(root / v.id, run_fingerprint(v.config))  # trained by this code: not stale
    return spec_path, root, ids


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC, f"{path} is not a PNG"
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def test_report_from_store_writes_every_format(store, tmp_path):
    from softennet.report.build import build_report

    spec_path, root, ids = store
    out = tmp_path / "reports" / "tiny"
    with pytest.warns(MissingRunWarning, match="Simple Pathways: 1 of 2 seeds finished"):
        report = build_report([spec_path], out, store=root, qualitative_frames=0)
    assert sorted(p.name for p in out.iterdir()) == ["figures", "report.html", "report.json", "report.md",
                                                    "runs.csv", "tables.tex"]
    md = (out / "report.md").read_text()
    data = json.loads((out / "report.json").read_text())
    cells = {r["label"]: r["cells"] for r in data["tables"][0]["rows"]}
    ci = {label: {k: "<br><sub>[{}, {}]</sub>".format(*c["shown_ci"]) if c["shown_ci"] else "" for k, c in row.items()}
          for label, row in cells.items()}
    soft, simple = ci["softennet"], ci["simple"]
    assert (f"| SoftEnNet | phantom | 2 | **0.220 ± 0.014**{soft['abs_rel']} | **0.850 ± 0.071**{soft['rmse']} | "
            f"**0.620 ± 0.014**{soft['a1']} | **0.810 ± 0.014**{soft['lumen_iou']} |") in md
    # one seed: no interval; one seed shared with the best gives no t interval either, so it cannot be told (†)
    marks = {k: "†" if c["same_as_best"] else "" for k, c in cells["simple"].items()}
    assert set(simple.values()) == {""} and cells["softennet"]["abs_rel"]["ci"][0] < 0.220 < cells["softennet"]["abs_rel"]["ci"][1]
    assert (f"| Simple Pathways¹ | phantom | 1/2 | <ins>0.250</ins>{marks['abs_rel']} | <ins>1.000</ins>{marks['rmse']} | "
            f"<ins>0.580</ins>{marks['a1']} | <ins>0.790</ins>{marks['lumen_iou']} |") in md
    assert data["tables"][0]["rankings"]["rmse"]["best"] == "softennet"
    assert f"seed 1 (run {ids[('simple', 1)]}) failed (RuntimeError: out of memory)" in md
    assert "| SoftEnNet (paper) | UCL 2019, quoted |  | 0.145 | 0.650 | 0.823 | 0.931 |" in md
    # provenance: spec hash, run ids, commit, data set, preset, device, date
    from softennet.sweep.spec import load_sweep

    spec = load_sweep(spec_path)
    for needle in (spec.spec_hash, "embedded phantom", "seed 0, 9 sequences x 60 frames", "**Preset**: cpu",
                   "**Device**: cpu", "**Training precision**: bf16", "**Training step**: compiled", "abc123def456",
                   "**Generated**: 20"):
        assert needle in md, needle
    tex = (out / "tables.tex").read_text()
    assert r"\multicolumn{3}{c}{Depth} & \multicolumn{1}{c}{Semantic}" in tex
    assert r"Simple Pathways\textsuperscript{1} & phantom & 1/2 & \underline{0.250}" in tex

    rows = list(csv.DictReader(io.StringIO((out / "runs.csv").read_text())))
    ours = [r for r in rows if r["source"] == "ours"]
    assert len(ours) == 6 and len([r for r in rows if r["source"] == "paper"]) == 11
    got = {(r["label"], int(r["seed"])): r for r in ours}
    assert float(got[("softennet", 1)]["rmse"]) == 0.80 and got[("softennet", 1)]["id"] == ids[("softennet", 1)]
    assert got[("simple", 1)]["state"] == "failed" and got[("simple", 1)]["abs_rel"] == ""
    assert got[("base_depth", 0)]["lumen_iou"] == "" and got[("base_depth", 0)]["data"] == "phantom"
    assert all(r["data"] == "UCL 2019" for r in rows if r["source"] == "paper")

    table = data["tables"][0]
    soft = next(r for r in table["rows"] if r["label"] == "softennet")
    assert soft["cells"]["rmse"]["mean"] == pytest.approx(0.85) and soft["cells"]["rmse"]["mark"] == "best"
    assert soft["cells"]["rmse"]["values"] == [0.90, 0.80]
    assert table["reference"]["table"] == "table1" and table["reference"]["data"] == "UCL 2019"
    assert data["provenance"]["sweeps"][0]["spec_hash"] == spec.spec_hash
    assert {r["id"] for r in data["provenance"]["runs"]} == set(ids.values())
    assert len(data["provenance"]["warnings"]) == 1

    figs = [p for _, p in report.figures]
    names = sorted(p.name for p in figs)
    assert names == sorted([f"curves_base_depth_{ids[('base_depth', 0)][:8]}.png",
                            f"curves_simple_{ids[('simple', 0)][:8]}.png",
                            f"curves_softennet_{ids[('softennet', 0)][:8]}.png", "tiny-table1_ablation.png"])
    for p in figs:
        w, h = _png_size(p)
        assert w > 300 and h > 150
    page = (out / "report.html").read_text()
    assert page.count('src="data:image/png;base64,') == len(figs)
    assert "http://" not in page and "https://" not in page
    assert "<strong>0.220&nbsp;±&nbsp;0.014</strong>" in page and "Missing or unfinished runs" in page
    assert not list(out.rglob("*.tmp"))


SPEC3 = """\
name: tiny-table3
base: cpu
seeds: [0, 1]
variants:
  - {label: softennet, display: SoftEnNet, paper_row: "0.0001 -> 1"}
  - {label: alpha_fixed, display: "alpha = 0.01", paper_row: "0.01", overrides: {alpha.mode: fixed, alpha.value: 0.01}}
report: {caption: "TFG PAC-alpha ablation on UCL 2019 synthetic data", columns: [rmse, a1], reference: table3}
"""


def test_two_tables_share_a_run_and_never_call_phantom_ucl(store, tmp_path):
    from softennet.report.build import build_report

    spec_path, root, ids = store
    spec3 = tmp_path / "tiny3.yaml"
    spec3.write_text(SPEC3)
    with pytest.warns(MissingRunWarning):
        report = build_report([spec_path, spec3], tmp_path / "two", store=root, qualitative_frames=0)
    assert [t.name for t in report.tables] == ["tiny-table1", "tiny-table3"]
    t3 = report.tables[1]
    # the SoftEnNet run is the same id in both sweeps: its numbers appear, alpha_fixed was never run
    assert t3.rows[0].cells["rmse"].text == "0.850" and t3.rows[1].n_done == 0
    assert t3.caption.startswith("TFG PAC-alpha ablation on the phantom data. Our runs: embedded phantom")
    assert [r.name for r in t3.reference_rows][-1] == "0.0001 -> 1"
    curves = [p.name for _, p in report.figures if p.name.startswith("curves_softennet")]
    assert len(curves) == 1
    assert (tmp_path / "two" / "figures" / "tiny-table3_ablation.png").is_file()
    md = (tmp_path / "two" / "report.md").read_text()
    assert "TFG PAC-alpha ablation on the phantom data" in md and "| 0.0001 -> 1 (paper) |" in md


def test_strict_report_fails_and_writes_nothing(store, tmp_path, capsys):
    from softennet.cli import main
    from softennet.report.build import build_report

    spec_path, root, ids = store
    out = tmp_path / "strict"
    with pytest.raises(IncompleteRunsError, match=ids[("simple", 1)]):
        build_report([spec_path], out, store=root, strict=True, qualitative_frames=0)
    assert not out.exists()
    assert main(["report", str(spec_path), "--store", str(root), "--out", str(out), "--strict"]) == 2
    err = capsys.readouterr().err
    assert "--strict" in err and "Simple Pathways" in err and "failed (RuntimeError: out of memory)" in err
    assert not out.exists()


def test_cli_report_without_strict_warns_and_succeeds(store, tmp_path, capsys):
    from softennet.cli import main

    spec_path, root, _ = store
    out = tmp_path / "cli"
    rc = main(["report", str(spec_path), "--store", str(root), "--out", str(out), "--qualitative-frames", "0",
               "--format", "md,json", "--json"])
    assert rc == 0
    captured = capsys.readouterr()
    assert "warning:" in captured.err and "Simple Pathways" in captured.err
    printed = json.loads(captured.out)
    assert sorted(printed["files"]) == ["json", "md"] and len(printed["figures"]) == 4  # stdout is pure JSON
    assert sorted(p.name for p in out.iterdir()) == ["figures", "report.json", "report.md"]
    assert main(["report", str(spec_path), "--out", str(out), "--format", "pdf"]) == 2


def test_corrupt_metrics_file_names_the_file(store, tmp_path):
    from softennet.errors import DataError
    from softennet.report.build import build_report

    spec_path, root, ids = store
    bad = root / ids[("softennet", 0)] / "metrics.json"
    bad.write_text("{not json")
    with pytest.raises(DataError, match=str(bad)):
        build_report([spec_path], tmp_path / "x", store=root, figures=False)


def test_run_state_follows_the_store(tmp_path):
    from softennet.errors import DataError
    from softennet.report.runs import run_state
    from softennet.sweep.store import RunStore

    store = RunStore(tmp_path)
    assert run_state(tmp_path / "nope", store) == ("missing", "")
    run = tmp_path / "r1"
    run.mkdir()
    assert run_state(run, store) == ("pending", "not started")
    # a status left at "running" by a process that died: no live lease, so the store says pending
    (run / "status.json").write_text(json.dumps({"state": "running"}))
    assert run_state(run, store)[0] == "pending" and run_state(run)[0] == "running"
    (run / "metrics.json").write_text("[1, 2]")
    with pytest.raises(DataError, match="metrics.json: expected a JSON object"):
        run_state(run, store)
    (run / "metrics.json").write_text(json.dumps({"rmse": 1.0}))
    assert run_state(run, store) == ("done", "")


# ---------------------------------------------------------------------------------------------
# the qualitative grid


def test_qualitative_grid_from_a_saved_checkpoint(tmp_path, write_checkpoint, tiny_config):
    torch = pytest.importorskip("torch")
    import numpy as np

    from softennet.nets.softennet import SoftEnNet
    from softennet.report.figures import qualitative_grid
    from softennet.report.qualitative import frame_indices, load_model, predict_samples

    cfg = tiny_config(**{"model.pathway": "none"})  # both tasks, no PAC: cheap on a shared CPU
    torch.manual_seed(0)
    model = SoftEnNet.from_config(cfg.model)
    write_checkpoint(tmp_path, cfg, model, "best")
    loaded = load_model(tmp_path)
    g = torch.Generator().manual_seed(1)
    dataset = [{"target": torch.rand(3, 32, 32, generator=g),
                "depth_target": 1 + 10 * torch.rand(1, 32, 32, generator=g),
                "has_depth": torch.tensor(True)} for _ in range(2)]
    samples = predict_samples(dataset, [0, 1], loaded)
    model.eval()
    with torch.no_grad():
        ref = model(dataset[0]["target"][None])
    prob = torch.softmax(ref["lumen_logits"], 1)[0, 1].numpy()
    np.testing.assert_allclose(samples[0]["lumen"], prob, atol=1e-6)
    for s, item in zip(samples, dataset):
        assert s["depth"].shape == (32, 32) and s["image"].shape == (32, 32, 3)
        gt = item["depth_target"][0].numpy()
        assert np.median(s["depth"]) == pytest.approx(np.median(gt), rel=1e-3)  # median scaling
    assert frame_indices(10, 3) == [0, 4, 9] and frame_indices(2, 5) == [0, 1]
    path = qualitative_grid(samples, tmp_path / "grid.png", title="t")
    w, h = _png_size(path)
    assert w > h > 200  # 4 columns (input, gt, depth, lumen) x 2 rows


def test_load_model_without_checkpoint_is_a_data_error(tmp_path):
    pytest.importorskip("torch")
    from softennet.config import dump_yaml, load_config
    from softennet.errors import DataError
    from softennet.report.qualitative import load_model

    (tmp_path / "config.yaml").write_text(dump_yaml(load_config("cpu")))
    with pytest.raises(DataError, match=r"best\.pt: no such checkpoint"):
        load_model(tmp_path)


def test_latex_and_markdown_escape_user_text():
    assert latex.escape("α = 0.01 → 1, a_b & 50% #1") == r"$\alpha$ = 0.01 $\rightarrow$ 1, a\_b \& 50\% \#1"
    assert latex.escape("{x}~^\\") == r"\{x\}\textasciitilde{}\textasciicircum{}\textbackslash{}"
    assert latex.escape("1e-4 -> 1, a<b|c") == r"1e-4 -\textgreater{} 1, a\textless{}b\textbar{}c"
    assert markdown.escape("w|l *x* a_b") == r"w\|l \*x\* a\_b"
    runs = [_run("a", "w_d | w_l", 0, "done", rmse=0.5)]
    md = markdown.render_table(aggregate_table("t", runs, ["rmse"], data_label="phantom"))
    assert "| w\\_d \\| w\\_l | phantom | 0.500 |" in md  # one value: nothing to rank against


def test_atomic_write_leaves_no_temp_and_a_readable_file(tmp_path):
    import os
    import stat

    from softennet.report.files import atomic_write_text

    path = atomic_write_text(tmp_path / "a" / "x.md", "one")
    atomic_write_text(path, "two")
    assert path.read_text() == "two" and os.listdir(path.parent) == ["x.md"]
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~mask


def test_read_json_tells_a_missing_file_from_a_corrupt_one(tmp_path):
    from softennet.errors import DataError
    from softennet.runfiles import CorruptFileError, MissingFileError, read_json

    path = tmp_path / "status.json"
    assert read_json(path, "run status") is None  # absent: None, unless required
    with pytest.raises(MissingFileError, match=f"{path}: run status is missing"):
        read_json(path, "run status", required=True)
    path.write_text('{"state": "done"}')
    assert read_json(path, "run status", required=True) == {"state": "done"}
    for text, match in [("", "not valid JSON, expected run status"), ('{"state": ', "not valid JSON"),
                        ("[1, 2]", r"expected a JSON object \(run status\), got a JSON array"),
                        ("3", "expected a JSON object .*, got a number")]:
        path.write_text(text)
        with pytest.raises(CorruptFileError, match=f"{path}: {match}"):
            read_json(path, "run status")
    path.write_bytes(b'{"a": "\xff"}')  # not UTF-8
    with pytest.raises(CorruptFileError, match=str(path)):
        read_json(path, "run status")
    assert read_json(path.with_name("list.json"), "x", expect=list) is None
    path.write_text("[1, 2]")
    assert read_json(path, "numbers", expect=list) == [1, 2] and read_json(path, "any", expect=None) == [1, 2]
    with pytest.raises(DataError, match=f"{tmp_path}: cannot read a folder"):
        read_json(tmp_path, "a folder")
    assert issubclass(CorruptFileError, DataError) and not issubclass(CorruptFileError, MissingFileError)


def test_report_and_export_raise_on_a_corrupt_metrics_file(tmp_path):
    from softennet.deployment.export import read_metrics
    from softennet.report.runs import read_env, run_state
    from softennet.runfiles import CorruptFileError

    run = tmp_path / "r1"
    run.mkdir()
    assert read_metrics(run) == {} and read_env(run) == {}
    (run / "status.json").write_text('{"state": "fail')  # never read as "no status"
    with pytest.raises(CorruptFileError, match=f"{run / 'status.json'}: not valid JSON, expected run status"):
        run_state(run)
    (run / "metrics.json").write_text("{")
    with pytest.raises(CorruptFileError, match=f"{run / 'metrics.json'}: not valid JSON, expected final test metrics"):
        read_metrics(run)
    with pytest.raises(CorruptFileError, match="metrics.json"):
        run_state(run)
    (run / "env.json").write_text("nul")
    with pytest.raises(CorruptFileError, match="env.json: not valid JSON"):
        read_env(run)


def test_reference_note_is_shown_under_the_table():
    from softennet.report.build import load_reference

    ref = load_reference()["table2"]
    t = aggregate_table("t2", RUNS[:2], ["rmse", "a1"], reference=ref, reference_key="table2")
    note = "Note on the paper's numbers: the Depth row here (rmse 0.681) differs from Table I's Baseline Depth"
    assert note in markdown.render_table(t)
    assert note.replace("_", r"\_") in latex.render_table(t)


@pytest.mark.skipif(__import__("shutil").which("pdflatex") is None, reason="pdflatex not installed")
def test_latex_table_compiles_with_booktabs(tmp_path):
    import subprocess

    body = latex.render_table(_table())
    doc = ("\\documentclass{article}\n\\usepackage[T1]{fontenc}\n\\usepackage{booktabs}\n"
           "\\begin{document}\n" + body + "\\end{document}\n")
    (tmp_path / "t.tex").write_text(doc)
    proc = subprocess.run(["pdflatex", "-interaction=nonstopmode", "-halt-on-error", "t.tex"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stdout[-2000:]
    assert (tmp_path / "t.pdf").stat().st_size > 1000


def test_regenerated_report_drops_curves_of_runs_no_longer_in_it(store, tmp_path):
    from softennet.report.build import build_report

    spec_path, root, ids = store
    out = tmp_path / "reports" / "tiny"
    (out / "figures").mkdir(parents=True)
    stale = out / "figures" / "curves_softennet_deadbeef.png"
    stale.write_bytes(PNG_MAGIC)
    other = out / "figures" / "my_notes.png"
    other.write_bytes(PNG_MAGIC)
    with pytest.warns(MissingRunWarning):
        report = build_report([spec_path], out, store=root, qualitative_frames=0)
    curves = sorted(p.name for p in (out / "figures").glob("curves_*.png"))
    assert curves and "curves_softennet_deadbeef.png" not in curves
    assert curves == sorted(Path(p).name for _, p in report.figures if Path(p).name.startswith("curves_"))
    assert other.exists()
