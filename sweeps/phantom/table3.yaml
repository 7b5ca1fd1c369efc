# CPU twin of the paper's Table III on the embedded phantom (base: sweeps/phantom/base.yaml).
# The schedule row is the base configuration: the cpu preset's compression of the paper's literal
# schedule (1e-4 x2.5 per epoch; over these 5 epochs it ends at 0.0039). schedule_to_one is an extra
# row, not in the paper, as in sweeps/paper/table3.yaml: x10 per epoch, reaching 1 in epoch 4.
name: phantom-table3
description: Ablation on the TFG PAC-alpha (phantom twin of paper Table III)
base: base.yaml
seeds: [0, 1, 2]             # every row at three seeds: the tables show mean ± std and CIs
variants:
  - label: "alpha={alpha}"
    display: "{alpha}"
    paper_row: "{alpha}"
    overrides: {alpha.mode: fixed}
    grid:
      alpha.value: [0.0001, 0.001, 0.01, 0.1, 1.0]
  - label: softennet
    display: "0.0001 -> 0.0039 (x2.5 / epoch)"
    paper_row: "0.0001 -> 1"
  - label: schedule_to_one
    display: "0.0001 -> 1 (x10 / epoch)"
    overrides: {alpha.factor: 10.0}
select: {metric: rmse, mode: min}
report:
  title: "Table III (phantom): PAC-alpha"
  caption: Ablation on the TFG PAC-alpha
  columns: [rmse, a1, lumen_iou, mean_iou]
  reference: table3
claims:                       # the paper's claim 4, tested by the report (docs/verdicts.md)
  - name: the alpha schedule beats each fixed alpha
    better: softennet
    than: [alpha=0.0001, alpha=0.001, alpha=0.01, alpha=0.1, alpha=1.0]
    metrics: [rmse, a1, lumen_iou, mean_iou]
    primary: rmse             # the table's selection metric and first column (the paper's Table III has no abs_rel)
    margin: 0.1               # ~7% of rmse 1.3-1.5 here (as 0.01 is of abs_rel), 1.4x the seed sd of a paired difference (0.073)
resources: {num_cpus: 1, num_gpus: 0}
retries: 1
store: ../../runs
