"""Paper-style reports regenerated from the run store (never trains).

- :mod:`~softennet.report.aggregate`: runs -> tables (mean ± std over seeds, ranks on rounded values)
- :mod:`~softennet.report.markdown`, :mod:`~softennet.report.latex`, :mod:`~softennet.report.html`,
  :mod:`~softennet.report.rawdata` (CSV, JSON): one aggregation, several formats
- :mod:`~softennet.report.figures` (matplotlib) and :mod:`~softennet.report.qualitative` (torch,
  imported only when the qualitative grid is drawn)
- :mod:`~softennet.report.runs`, :mod:`~softennet.report.provenance`: what is read from the store
- :mod:`~softennet.report.frame_metrics`, :mod:`~softennet.report.seed_stats`,
  :mod:`~softennet.report.verdicts`, :mod:`~softennet.report.table_stats`: the statistics core
  (per-frame table values, seed-level t intervals and tests, Holm over the primary comparisons,
  TOST, seeds needed, verdicts; docs/verdicts.md); :mod:`~softennet.report.simulate`: synthetic
  per-frame tables with a known truth, for the calibration tests
- :mod:`~softennet.report.run_frames` (each run's ``metrics_frames.csv``),
  :mod:`~softennet.report.table_marks` (CIs and "indistinguishable from best" on a table),
  :mod:`~softennet.report.claims` (the declared claims' verdicts over the whole report)
- :mod:`~softennet.report.readme`: the README's results block, generated from ``report.json``
- :mod:`~softennet.report.build`: the glue from sweep specs to ``reports/<name>/``
- :mod:`~softennet.report.mlflow_export`: the store's runs as MLflow runs in a
  tracking store (``softennet runs export-mlflow``)
"""
