"""The calibration table of docs/verdicts.md: the report's verdicts measured on simulated data sets
with a known truth (softennet.report.simulate), the same data sets tests/test_calibration.py checks.

For each setting (S paired seeds, AR(1) frame correlation rho, training spread / frame spread ratio),
2000 data sets at a true difference of 0 (2 sequences of 10 frames): the share whose 95% t interval
holds the truth, per metric, and the share of comparisons judged alone that get supported or
contradicted; then, for 1000 reports of 15 primary comparisons at a true difference of 0 (margins of
1.5 sd of the paired difference), the share of reports with any false verdict.

Usage: ``python scripts/calibration_table.py`` (about half a minute; prints Markdown).
"""
import sys

import numpy as np

from softennet.report.frame_metrics import default_metric_stats
from softennet.report.simulate import (Scenario, coverage, d_sd, false_verdict_share, null_reports, seed_differences,
                                       simulate, single_verdicts)

SEED = 22  # tests/test_calibration.py's
STATS = default_metric_stats()


def main() -> None:
    rng = np.random.default_rng(SEED)
    print("| Seeds | rho | seed / frame spread | 95% CI covers: abs_rel | lumen IoU | false verdicts at 0 |")
    print("|--:|--:|--:|--:|--:|--:|")
    for s in (3, 5, 8):
        for rho in (0.0, 0.9):
            for ratio in (0.0, 4.0):
                sim = simulate(Scenario(s, rho=rho, seed_ratio=ratio, n_sequences=2), 2000, rng)
                cells, words = [], []
                for metric in ("abs_rel", "lumen_iou"):
                    d = seed_differences(sim, STATS[metric])
                    cells.append(f"{100 * coverage(d, 0.0):.1f}%")
                    words += single_verdicts(d, STATS[metric].direction)
                print(f"| {s} | {rho:g} | {ratio:g} | {' | '.join(cells)} | {100 * false_verdict_share(words):.1f}% |")
                print(f"done S={s} rho={rho} ratio={ratio}", file=sys.stderr)
    print()
    print("| Seeds | reports of 15 null primary comparisons with a false verdict | equivalent per report |")
    print("|--:|--:|--:|")
    for s in (3, 5, 8):
        sc = Scenario(s, rho=0.9, seed_ratio=4.0)
        false, equivalent = null_reports(sc, 15, 1000, np.random.default_rng(SEED + s), margin=1.5 * d_sd(sc))
        print(f"| {s} | {100 * false:.1f}% | {equivalent:.1f} |")


if __name__ == "__main__":
    main()
