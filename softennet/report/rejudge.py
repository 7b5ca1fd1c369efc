"""``softennet report --rejudge REPORT_DIR SPEC...``: a saved report re-judged by the current method
from the values its ``report.json`` recorded, without its runs. No torch.

The seed-level method (docs/verdicts.md) needs one number per run: its table value of each
metric. ``report.json`` records every run's final metrics (``tables[].rows[].runs[].metrics``, with
its seed and id), so a report whose runs are gone (or whose retraining would take hours) can get the
current method's intervals, † marks and claims section from what it recorded. The claims (with
their ``primary`` and ``margin``) are the sweep files' current ones; each sweep is matched to the
report's table of its name, each row by label and each run by id and seed, and a sweep that
declares a row or run the report lacks (or the reverse) is an error naming them.

What is recomputed goes through the functions ``softennet report`` uses
(:func:`softennet.report.build.judge_tables`: :func:`~softennet.report.table_marks.annotate_table`
and :func:`~softennet.report.claims.claims_section`), on :class:`~softennet.report.verdicts.TableValues`
made here from the recorded metrics instead of from per-frame metrics. Everything else (means, stds,
bold and underline, footnotes, provenance, figures) is the report's as recorded; the provenance
gains a ``rejudged`` record (:func:`softennet.report.provenance.rejudged_entry`). Every file is
rendered before any is written: report.json, report.md, tables.tex, report.html (the figure files
re-embedded), runs.csv and, with ``readme``, the README's results block; figures/, model/ and
predict/ are left as they are.

The recorded values are the runs' ``metrics.json`` values, which the run store's path checks against
the per-frame values (they agree to the evaluation's precision); a run the original report found
without per-frame metrics is judged here from its recorded value like the others.
"""
from __future__ import annotations

import datetime as _dt
import json
import math
from pathlib import Path
from typing import Callable, Mapping, Optional, Sequence, Union

from softennet.errors import UserError
from softennet.report.aggregate import RunResult, Table
from softennet.report.build import FORMATS, Report, default_title, judge_tables, render_files, write_files
from softennet.report.claims import metrics_of
from softennet.report.files import atomic_write_text
from softennet.report.frame_metrics import MetricStat, default_metric_stats
from softennet.report.provenance import rejudged_entry
from softennet.report.rawdata import table_from_dict
from softennet.report.readme import check_readme, readme_with_block
from softennet.report.verdicts import METHOD, RowValues, TableValues, row_has_metric
from softennet.runfiles import git_info
from softennet.sweep.spec import load_sweeps

REPORT_FILE = "report.json"
EARLIER_METHOD = "the earlier hierarchical percentile bootstrap"


def read_report(report_dir: Path) -> dict:
    """The parsed ``report_dir/report.json``; a :class:`UserError` naming it when absent or broken."""
    path = Path(report_dir) / REPORT_FILE
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise UserError(f"--rejudge: {path}: cannot read the report ({exc.strerror})") from None
    except json.JSONDecodeError as exc:
        raise UserError(f"--rejudge: {path}: not valid JSON ({exc})") from None
    for key in ("provenance", "tables"):
        if key not in data:
            raise UserError(f"--rejudge: {path}: no {key!r}: expected a report.json written by `softennet report`")
    return data


def _check_runs(spec, table: Table, where: str) -> None:
    """Every run ``spec`` declares is in ``table`` (same row label, id and seed), and no other."""
    rows = {row.label: row for row in table.rows}
    declared = set()
    for v in spec.variants:
        if v.label not in rows:
            raise UserError(f"{where}: table {spec.name!r} has no row {v.label!r}, which {spec.path} declares "
                            f"(its rows: {', '.join(rows)})")
        run = next((r for r in rows[v.label].runs if r.id == v.id), None)
        if run is None or run.seed != v.seed:
            recorded = ", ".join(f"{r.id} (seed {r.seed})" for r in rows[v.label].runs)
            raise UserError(f"{where}: table {spec.name!r}, row {v.label!r}: no run {v.id} of seed {v.seed}, "
                            f"which {spec.path} declares (the report has {recorded}); "
                            "re-judge with the sweep files (and --set/--seeds) the report was made from")
        declared.add(v.id)
    extra = [(row.label, r) for row in table.rows for r in row.runs if r.id not in declared]
    if extra:
        label, run = extra[0]
        raise UserError(f"{where}: table {spec.name!r}, row {label!r}: run {run.id} (seed {run.seed}) is not "
                        f"declared by {spec.path} ({len(extra)} such runs)")


def match_tables(specs, data: Mapping, where: str) -> tuple[list[Table], list[Table]]:
    """(the report's table of each spec, in the specs' order; its other tables: pseudo-labels,
    ``eval_on``), read back with :func:`softennet.report.rawdata.table_from_dict`."""
    made_from = [s["name"] for s in (data["provenance"].get("sweeps") or [])]
    given = [spec.name for spec in specs]
    missing = [name for name in made_from if name not in given]
    if missing:
        raise UserError(f"{where}: the report was made from the sweeps {', '.join(made_from)}; give each of their "
                        f"files (missing: {', '.join(missing)}), since the claims of all of them form one family")
    tables = {d["name"]: d for d in data["tables"]}
    main = []
    for spec in specs:
        if spec.name not in tables:
            raise UserError(f"{where}: no table of sweep {spec.name!r} ({spec.path}); its tables: "
                            f"{', '.join(tables)}")
        table = table_from_dict(tables[spec.name])
        _check_runs(spec, table, where)
        main.append(table)
    extra = [table_from_dict(d) for d in data["tables"] if d["name"] not in given]
    return main, extra


def _recorded(run: RunResult, metric: str, where: str) -> Optional[float]:
    """The run's recorded value of ``metric`` (``None`` when it has none); an error for a value
    that is not a finite number."""
    value = (run.metrics or {}).get(metric)
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise UserError(f"{where}: row {run.label!r}, seed {run.seed} (run {run.id}): {metric} is {value!r}, "
                        "not a finite number")
    return float(value)


def _n_frames(runs: Sequence[RunResult]) -> Optional[int]:
    """The test frames the runs recorded (``n_frames`` of their metrics) when they agree, else ``None``."""
    counts = {(r.metrics or {}).get("n_frames") for r in runs}
    count = counts.pop() if len(counts) == 1 else None
    return count if isinstance(count, int) and not isinstance(count, bool) else None


def recorded_values(table: Table, metrics: Sequence[str], stats: Optional[Mapping[str, MetricStat]] = None,
                    where: str = REPORT_FILE) -> TableValues:
    """The per-seed table values of ``metrics`` of ``table``'s rows, from the metrics its finished
    runs recorded: the counterpart of :meth:`softennet.report.run_frames.TableFrames.values`. A
    row with no finished run is unavailable; a metric only some seeds of a row recorded is an error."""
    stats = default_metric_stats() if stats is None else stats
    out = TableValues()
    for row in table.rows:
        usable = [r for r in row.runs if r.usable]
        if not usable:
            out.unavailable[row.label] = f"row {row.label!r} has no finished run"
            continue
        by_metric = {}
        for metric in dict.fromkeys(m for m in metrics if m in stats):
            values = {r.seed: _recorded(r, metric, f"{where}: table {table.name!r}") for r in usable}
            present = {seed: value is not None for seed, value in values.items()}
            if row_has_metric(f"{row.label!r} of table {table.name!r}", present, metric, source="recorded metrics"):
                by_metric[metric] = values
        out.rows[row.label] = RowValues(by_metric, _n_frames(usable))
    return out


def _figures(records: Sequence[Mapping], report_dir: Path, where: str) -> list[tuple[str, Path]]:
    """(caption, file) of each figure the report lists, in ``report_dir/figures`` where every
    report writes them; an error naming a figure that is not there (the HTML embeds them)."""
    out = []
    for record in records:
        path = report_dir / "figures" / Path(record["file"]).name
        if not path.is_file():
            raise UserError(f"{where}: figure {record['file']} ({record['caption']!r}) is not in "
                            f"{report_dir / 'figures'}: report.html embeds every figure of the report")
        out.append((record["caption"], path))
    return out


def rejudge_report(report_dir: Union[str, Path], spec_paths: list, *, readme: Optional[Union[str, Path]] = None,
                   options=None, now: Optional[_dt.datetime] = None,
                   log: Optional[Callable[[str], None]] = None):
    """Re-judge the report in ``report_dir`` with the claims of ``spec_paths`` (see the module doc)
    and rewrite its files (and ``readme``'s results block); returns the
    :class:`~softennet.report.build.Report`. Nothing is written when anything fails."""
    log = log or (lambda msg: None)
    report_dir = Path(report_dir)
    if readme is not None:
        check_readme(Path(readme))
    data = read_report(report_dir)
    where = str(report_dir / REPORT_FILE)
    specs = load_sweeps([Path(p) for p in spec_paths], options)
    tables, extra_tables = match_tables(specs, data, where)
    values = [recorded_values(table, metrics_of(spec, table), where=where) for spec, table in zip(specs, tables)]
    claims = judge_tables(specs, tables, values, log)
    provenance = dict(data["provenance"])
    report_warnings = list(provenance.pop("warnings", None) or [])
    figures = _figures(provenance.pop("figures", None) or [], report_dir, where)
    # the method the report was generated with (a report re-judged before says so in its record)
    from_method = ((provenance.get("rejudged") or {}).get("from_method")
                   or (data.get("statistics") or {}).get("method") or EARLIER_METHOD)
    provenance["rejudged"] = rejudged_entry(
        data["provenance"], METHOD, from_method,
        [{"name": s.name, "path": str(s.path), "spec_hash": s.spec_hash} for s in specs], git_info(), now=now)
    provenance["rejudged"]["overrides"] = dict(options.overrides) if options is not None else {}
    report = Report(title=provenance.get("title") or default_title(specs), tables=tables, provenance=provenance,
                    claims=claims, extra_tables=extra_tables, figures=figures, warnings=report_warnings)
    files = render_files(report, report_dir, FORMATS)
    readme_text = None
    if readme is not None:
        old, readme_text = readme_with_block(Path(readme), json.loads(files["json"][1]), files["json"][0])
        readme_text = None if readme_text == old else readme_text
    write_files(report, files)
    if readme is not None:
        if readme_text is not None:
            atomic_write_text(Path(readme), readme_text)
        report.files["readme"] = Path(readme)
        log(f"results block of {readme} rewritten from {files['json'][0]}")
    log(f"{where}: re-judged under {METHOD} from the values it recorded ({from_method} before); "
        f"{len(claims['claims'])} comparisons")
    return report


__all__ = ["rejudge_report", "recorded_values", "match_tables", "read_report", "REPORT_FILE"]
