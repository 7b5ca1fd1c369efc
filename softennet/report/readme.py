"""The README's results block, generated from a report's ``report.json`` (``softennet report ...
--readme README.md``).

The block is the text between :data:`BEGIN` and :data:`END` in the README. It is a pure function
of ``report.json`` and of where that file lies relative to the README (:func:`results_block`): what
data the runs are on (so phantom results are never read as UCL 2019 ones), the runs behind it, the
command that made it, Table I (the table reproducing the paper's Table I, else the first), and each
primary comparison's verdict with its seeds and the seeds it would need, then every comparison. Everything outside the markers is left as it is.
A test regenerates the block from the committed report and compares, so the README cannot drift
from the report it cites.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Mapping, Optional

import yaml

from softennet.errors import UserError
from softennet.report.files import atomic_write_text
from softennet.report.claims import (HEADERS, claim_cells, claims_legend, is_primary, metric_header,
                                     sequential_sentence, verdict_counts)
from softennet.report.markdown import escape, render_table
from softennet.report.verdicts import METHOD
from softennet.report.provenance import rejudged_sentence
from softennet.report.rawdata import table_from_dict

BEGIN = "<!-- softennet:results:begin -->"
END = "<!-- softennet:results:end -->"


def _split(text: str, where: str) -> tuple[str, str, str]:
    """(before BEGIN, the block, from END on); a :class:`UserError` naming ``where`` without one
    pair of markers in order."""
    counts = (text.count(BEGIN), text.count(END))
    if counts != (1, 1) or text.index(BEGIN) > text.index(END):
        raise UserError(f"{where}: expected one {BEGIN} line and, after it, one {END} line around the "
                        f"results block (found {counts[0]} and {counts[1]}): add them where the results go")
    start = text.index(BEGIN) + len(BEGIN)
    end = text.index(END)
    return text[:start], text[start:end], text[end:]


def check_readme(path: Path) -> None:
    """Fail early (before a report is built) when ``path`` cannot take a results block."""
    if not path.is_file():
        raise UserError(f"--readme: {path} does not exist")
    _split(path.read_text(encoding="utf-8"), str(path))


def current_block(text: str, where: str = "README") -> str:
    """The text between the markers of a README."""
    return _split(text, where)[1]


def _main_table(report: Mapping) -> Optional[dict]:
    tables = report.get("tables") or []
    return next((t for t in tables if (t.get("reference") or {}).get("table") == "table1"), tables[0] if tables else None)


def _runs_line(report: Mapping) -> str:
    """How many runs, seeds and steps the tables hold, and what training cost (from the runs' metrics)."""
    runs, declared, finished = {}, set(), set()
    for table in report.get("tables") or []:
        for row in table["rows"]:
            declared.add(len(row["runs"]))
            finished.add(sum(1 for run in row["runs"] if run.get("metrics")))
            runs.update({run["id"]: run.get("metrics") or {} for run in row["runs"]})
    done = [m for m in runs.values() if m]
    steps = sorted({int(m["steps"]) for m in done if isinstance(m.get("steps"), (int, float))})
    wall = sum(float(m["train_wall_s"]) for m in done if isinstance(m.get("train_wall_s"), (int, float)))
    seed_text = "/".join(str(n) for n in sorted(finished)) or "0"
    plural = "s" if finished != {1} else ""
    if finished == declared:
        line = f"{len(runs)} distinct runs ({len(done)} finished), {seed_text} seed{plural} per row"
    else:  # some rows lack seeds: say how many each has of how many the specs declare
        line = (f"{len(runs)} distinct runs ({len(done)} finished), {seed_text} finished seed{plural} per row "
                f"of {'/'.join(str(n) for n in sorted(declared))} declared")
    if steps:
        line += f", {steps[0] if len(steps) == 1 else f'{steps[0]}-{steps[-1]}'} training steps per run"
    if wall:
        line += f", {wall / 60:.1f} minutes of training summed over the runs"
    return line + "."


def _data_line(report: Mapping) -> str:
    prov = report.get("provenance") or {}
    datasets = "; ".join(prov.get("datasets") or []) or "unknown data"
    main = _main_table(report) or {}
    label = (main.get("data") or "our").capitalize()
    line = f"**{escape(label)} results**: {escape(datasets)}."
    if all(t.get("data") != "UCL 2019" for t in report.get("tables") or []):
        line += " These are not UCL 2019 results; the paper's rows are quoted beside them, not reproduced."
    return line


def _provenance_line(report: Mapping) -> str:
    prov = report.get("provenance") or {}
    git = prov.get("git") or {}
    commit = (git.get("commit") or "unknown")[:12] + (" (dirty)" if git.get("dirty") else "")
    devices = ", ".join(prov.get("devices") or []) or "unknown"
    line = f"Report generated {prov.get('generated', 'at an unknown time')} at commit {commit}; runs on: {devices}."
    rejudged = rejudged_sentence(prov)
    return line + (f" It was {rejudged}." if rejudged else "")


def _command(report: Mapping, report_dir: str, readme_name: str) -> str:
    prov = report.get("provenance") or {}
    if prov.get("rejudged"):
        specs = " ".join(s["path"] for s in prov["rejudged"].get("sweeps", []))
        sets = "".join(f" --set {key}={_yaml_value(value)}" for key, value in (prov["rejudged"].get("overrides") or {}).items())
        return f"softennet report --rejudge {report_dir} {specs}{sets} --readme {readme_name}"
    specs = " ".join(s["path"] for s in prov.get("sweeps", []))
    return f"softennet report {specs} --out {report_dir} --readme {readme_name}"


def _yaml_value(value) -> str:
    """A ``--set`` value as the command line takes it (YAML flow style: ``null``, ``9``, ``[S1, S2]``)."""
    return yaml.safe_dump(value, default_flow_style=True).strip().removesuffix("\n...").strip()


def _claims_part(report: Mapping, report_dir: str) -> list[str]:
    """Each primary comparison's verdict with its seeds and seeds needed, and where the report lists
    every comparison."""
    records = report.get("claims") or []
    skipped = report.get("claims_not_evaluated") or []
    if not records and not skipped:
        return ["### Claims", "", "No claims: the sweeps of this report declared none when it was made.", ""]
    summary = f"{len(records)} comparisons: {verdict_counts(records)}." if records else "No comparison evaluated."
    lines = ["### Claims", "", summary + " The primary ones:", "",
             "| Claim | Table | Better | Than | Metric | Diff | 95% CI | Seeds | Verdict | Seeds needed |",
             "|:--|:--|:--|:--|:--|--:|--:|--:|:--|--:|"]
    for record in records:
        if is_primary(record):
            cells = dict(zip(HEADERS, claim_cells(record)))
            lines.append("| " + " | ".join(escape(cells[h]) for h in ("Claim", "Table", "Better", "Than", "Metric",
                                                                    "Diff", "95% CI", "Seeds", "Verdict",
                                                                    "Seeds needed")) + " |")
    for record in skipped:
        if record.get("primary", True):
            lines.append("| " + " | ".join(escape(c) for c in (record["name"], record["table"], record["better"],
                                                               record["than"], metric_header(record["metric"]))) +
                         f" | - | - | - | not evaluated: {escape(record['reason'])} | - |")
    if (report.get("statistics") or {}).get("method") != METHOD:  # an earlier method's verdicts: say so here too
        lines += [""] + claims_legend(report)
    elif (sentence := sequential_sentence(report)) is not None:
        lines += ["", sentence]
    lines += ["", f"Every comparison (primary and secondary, with p, p (Holm), margins and how to read them): "
                  f"`{report_dir}/report.md`, section Claims; the method: docs/verdicts.md.", ""]
    return lines


def results_block(report: Mapping, report_dir: str, readme_name: str = "README.md") -> str:
    """The block between the markers for ``report`` (a parsed ``report.json``) saved in
    ``report_dir`` (as the README names it, e.g. ``reports/phantom-cpu``)."""
    lines = ["", f"<!-- generated from {report_dir}/report.json by the command below; "
                 "edits between these markers are overwritten -->", "",
             _data_line(report) + " " + _runs_line(report) + " " + _provenance_line(report), "",
             "```bash", _command(report, report_dir, readme_name), "```", ""]
    main = _main_table(report)
    if main is not None:
        lines += [render_table(table_from_dict(main)).rstrip(), ""]
    lines += _claims_part(report, report_dir)
    return "\n".join(lines)


def readme_with_block(readme: Path, report: Mapping, report_json: Path) -> tuple[str, str]:
    """(the README's text now, its text with the results block of ``report``, a parsed
    ``report.json`` that is or will be saved at ``report_json``)."""
    readme = Path(readme)
    text = readme.read_text(encoding="utf-8")
    before, _, after = _split(text, str(readme))
    report_dir = Path(os.path.relpath(Path(report_json).parent.resolve(), readme.parent.resolve())).as_posix()
    return text, before + results_block(report, report_dir, readme.name) + after


def update_readme(readme: Path, report_json: Path) -> Path:
    """Rewrite the results block of ``readme`` from ``report_json`` (atomically; only the block changes)."""
    readme, report_json = Path(readme), Path(report_json)
    try:
        report = json.loads(report_json.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise UserError(f"{report_json}: cannot read the report ({exc})") from None
    text, new = readme_with_block(readme, report, report_json)
    if new != text:
        atomic_write_text(readme, new)
    return readme


__all__ = ["BEGIN", "END", "results_block", "update_readme", "readme_with_block", "check_readme", "current_block"]

