"""``softennet report SPEC... --out reports/NAME``: regenerate the paper's tables from the run store.

Never trains. Writes report.md, tables.tex, report.html (self-contained, figures embedded),
runs.csv, report.json and figures/*.png. Missing or unfinished runs are shown as a dash with a
footnote and a warning, rows built from stale runs (trained by other code or data) get a footnote
and a warning; ``--strict`` makes either an error (exit 2). ``--set``/``--seeds`` as for ``sweep``.
The claims the sweeps declare get verdicts from the runs' per-frame metrics (docs/verdicts.md). ``--readme README.md`` rewrites
the README's block between <!-- softennet:results:begin --> and <!-- softennet:results:end -->
from the new report.json.

``softennet report --rejudge reports/NAME SPEC...`` re-judges a saved report instead: its intervals,
marks and claims recomputed by the current method from the per-run values its report.json recorded
(the runs are not read), with the claims of the given sweep files; it rewrites the report's files
(and, with ``--readme``, the README block) in place.
"""
from __future__ import annotations

import argparse
import json

FORMATS = ("md", "tex", "html", "csv", "json")


# options that build a report from runs, which --rejudge (reading report.json only) refuses
BUILD_ONLY = {"out": "--out", "store": "--store", "strict": "--strict", "format": "--format",
              "no_figures": "--no-figures", "qualitative_frames": "--qualitative-frames", "title": "--title"}


def _make(args: argparse.Namespace, log):
    from softennet.commands.sweep import sweep_options
    from softennet.errors import UserError
    from softennet.report.build import build_report

    if args.rejudge is not None:
        given = [flag for key, flag in BUILD_ONLY.items() if getattr(args, key) not in (None, False)]
        if given:
            raise UserError(f"--rejudge rewrites a saved report from its report.json: {', '.join(given)} "
                            "do not apply")
        from softennet.report.rejudge import rejudge_report

        return rejudge_report(args.rejudge, args.specs, readme=args.readme, options=sweep_options(args), log=log)
    if args.out is None:
        raise UserError("report: give --out REPORT_DIR (or --rejudge REPORT_DIR to re-judge a saved report)")
    formats = tuple(f.strip() for f in args.format.split(",") if f.strip()) if args.format else FORMATS
    frames = 3 if args.qualitative_frames is None else args.qualitative_frames
    return build_report(args.specs, args.out, store=args.store, strict=args.strict, formats=formats,
                        figures=not args.no_figures, qualitative_frames=frames, title=args.title, log=log,
                        readme=args.readme, options=sweep_options(args))


def _run(args: argparse.Namespace) -> int:
    import warnings

    from rich.console import Console

    from softennet.report.aggregate import MissingRunWarning

    console = Console(stderr=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", MissingRunWarning)
        report = _make(args, lambda m: console.print(f"[dim]{m}[/]"))
    for w in caught:
        if issubclass(w.category, MissingRunWarning):
            console.print(f"[yellow]warning:[/] {w.message}")
        else:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    if args.json:
        print(json.dumps({"files": {k: str(v) for k, v in report.files.items()},
                          "figures": [str(p) for _, p in report.figures], "warnings": report.warnings,
                          "tables": [t.name for t in report.tables]}, indent=2))
    else:
        for kind, path in report.files.items():
            console.print(f"{kind:>5}: {path}")
        console.print(f"{len(report.figures)} figures, {len(report.warnings)} warnings")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="regenerate the paper's tables and figures from finished runs",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("specs", nargs="+", metavar="SPEC", help="sweep spec files (sweeps/*.yaml), one table each")
    p.add_argument("--out", help="report folder, e.g. reports/phantom-cpu (required unless --rejudge)")
    p.add_argument("--rejudge", metavar="REPORT_DIR",
                   help="re-judge the saved report in REPORT_DIR by the current verdict method from the values its "
                        "report.json recorded, with the claims of SPEC... (the runs are not read); rewrites its "
                        "report.json, report.md, tables.tex, report.html and runs.csv")
    p.add_argument("--store", help="run store folder (default: each spec's store:, relative to the spec file)")
    p.add_argument("--strict", action="store_true",
                   help="fail (exit 2) when a run is missing or unfinished, or a row is built from stale runs")
    from softennet.commands.sweep import add_sweep_options

    add_sweep_options(p, only=False)
    p.add_argument("--format", help=f"comma-separated subset of {','.join(FORMATS)} (default: all)")
    p.add_argument("--no-figures", action="store_true", help="skip the matplotlib figures")
    p.add_argument("--qualitative-frames", type=int,
                   help="test frames in the qualitative grid (default 3; 0: no grid; it loads checkpoints)")
    p.add_argument("--title", help="page title (default: the sweep names)")
    p.add_argument("--readme", metavar="README", help="also rewrite this README's results block (between "
                   "<!-- softennet:results:begin --> and <!-- softennet:results:end -->) from report.json")
    p.add_argument("--json", action="store_true", help="print what was written as JSON")
    p.set_defaults(func=_run)
