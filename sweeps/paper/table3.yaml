# Table III of the paper: fixed PAC-alpha versus the schedule starting at 1e-4 (GPU scale).
# The schedule row is the base configuration (the paper's text: doubled every 5 epochs, capped at 1;
# over 40 epochs it ends at 0.0128). schedule_to_one is an extra row, not in the paper: a schedule
# that does reach 1 (preset paper_alpha_to_one: x10 every 5 epochs).
name: paper-table3
description: Ablation on the TFG PAC-alpha (paper Table III)
base: base.yaml
variants:
  - label: "alpha={alpha}"
    display: "{alpha}"
    paper_row: "{alpha}"
    overrides: {alpha.mode: fixed}
    grid:
      alpha.value: [0.0001, 0.001, 0.01, 0.1, 1.0]
  - label: softennet
    display: "0.0001 -> 1"
    paper_row: "0.0001 -> 1"
  - label: schedule_to_one
    display: "0.0001 -> 1 (x10 / 5 epochs)"
    overrides: {alpha.factor: 10.0}
select: {metric: rmse, mode: min}
report:
  title: "Table III: PAC-alpha"
  caption: Ablation on the TFG PAC-alpha
  columns: [rmse, a1, lumen_iou, mean_iou]
  reference: table3
claims:                       # the paper's claim 4, tested by the report (docs/verdicts.md)
  - name: the alpha schedule beats each fixed alpha
    better: softennet
    than: [alpha=0.0001, alpha=0.001, alpha=0.01, alpha=0.1, alpha=1.0]
    metrics: [rmse, a1, lumen_iou, mean_iou]
    primary: rmse             # as sweeps/phantom/table2.yaml; no margin: no seed spread measured on this data yet
resources: {num_cpus: 4, num_gpus: 1}
retries: 1
store: ../../runs
