"""Paper-style reports regenerated from the run store (never trains).

- :mod:`~softennet.report.aggregate`: runs -> tables (mean ± std over seeds, ranks on rounded values)
- :mod:`~softennet.report.markdown`, :mod:`~softennet.report.latex`, :mod:`~softennet.report.html`,
  :mod:`~softennet.report.rawdata` (CSV, JSON): one aggregation, several formats
- :mod:`~softennet.report.figures` (matplotlib) and :mod:`~softennet.report.qualitative` (torch,
  imported only when the qualitative grid is drawn)
- :mod:`~softennet.report.runs`, :mod:`~softennet.report.provenance`: what is read from the store
- :mod:`~softennet.report.build`: the glue from sweep specs to ``reports/<name>/``
"""
