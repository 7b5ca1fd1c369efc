"""``softennet report SPEC... --out reports/NAME``: regenerate the paper's tables from the run store.

Never trains. Writes report.md, tables.tex, report.html (self-contained, figures embedded),
runs.csv, report.json and figures/*.png. Missing or unfinished runs are shown as a dash with a
footnote and a warning, rows built from stale runs (trained by other code or data) get a footnote
and a warning; ``--strict`` makes either an error (exit 2). ``--set``/``--seeds`` as for ``sweep``.
The claims the sweeps declare get verdicts from the runs' per-frame metrics (docs/verdicts.md). ``--readme README.md`` rewrites
the README's block between <!-- softennet:results:begin --> and <!-- softennet:results:end -->
from the new report.json.
"""
from __future__ import annotations

import argparse
import json

FORMATS = ("md", "tex", "html", "csv", "json")


def _run(args: argparse.Namespace) -> int:
    import warnings

    from rich.console import Console

    from softennet.report.aggregate import MissingRunWarning
    from softennet.commands.sweep import sweep_options
    from softennet.report.build import build_report

    console = Console(stderr=True)
    formats = tuple(f.strip() for f in args.format.split(",") if f.strip()) if args.format else FORMATS
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", MissingRunWarning)
        report = build_report(args.specs, args.out, store=args.store, strict=args.strict, formats=formats,
                              figures=not args.no_figures, qualitative_frames=args.qualitative_frames,
                              title=args.title, log=lambda m: console.print(f"[dim]{m}[/]"), readme=args.readme,
                              options=sweep_options(args))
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
    p.add_argument("--out", required=True, help="report folder, e.g. reports/phantom-cpu")
    p.add_argument("--store", help="run store folder (default: each spec's store:, relative to the spec file)")
    p.add_argument("--strict", action="store_true",
                   help="fail (exit 2) when a run is missing or unfinished, or a row is built from stale runs")
    from softennet.commands.sweep import add_sweep_options

    add_sweep_options(p, only=False)
    p.add_argument("--format", help=f"comma-separated subset of {','.join(FORMATS)} (default: all)")
    p.add_argument("--no-figures", action="store_true", help="skip the matplotlib figures")
    p.add_argument("--qualitative-frames", type=int, default=3,
                   help="test frames in the qualitative grid (0: no grid; it loads checkpoints)")
    p.add_argument("--title", help="page title (default: the sweep names)")
    p.add_argument("--readme", metavar="README", help="also rewrite this README's results block (between "
                   "<!-- softennet:results:begin --> and <!-- softennet:results:end -->) from report.json")
    p.add_argument("--json", action="store_true", help="print what was written as JSON")
    p.set_defaults(func=_run)
