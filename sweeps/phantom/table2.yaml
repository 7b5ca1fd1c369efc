# CPU twin of the paper's Table II on the embedded phantom (base: sweeps/phantom/base.yaml).
name: phantom-table2
description: Ablation on task weights (phantom twin of paper Table II)
base: base.yaml
seeds: [0, 1, 2]             # every row at three seeds: the tables show mean ± std and CIs
variants:
  - label: baseline_depth     # the same run as Table I's Baseline Depth
    display: Depth
    paper_row: Depth
    overrides: {model.tasks: [depth], model.pathway: none}
  - label: baseline_lumen
    display: Lumen
    paper_row: Lumen
    overrides: {model.tasks: [lumen], model.pathway: none}
  - label: "weights={w_depth},{w_lumen}"
    display: "SoftEnNet ({w_depth}, {w_lumen})"
    paper_row: "SoftEnNet ({w_depth}, {w_lumen})"
    overrides: {loss.weighting: fixed}
    zip:
      loss.w_depth: [0.4, 0.6, 0.7, 1.0]
      loss.w_lumen: [0.6, 0.4, 0.3, 1.0]
  - label: softennet
    display: SoftEnNet (L)
    paper_row: SoftEnNet (L)
select: {metric: rmse, mode: min}
report:
  title: "Table II: task weights"
  caption: Ablation on task weights (w_d, w_l); L = learned (homoscedastic uncertainty)
  columns: [rmse, a1, lumen_iou, mean_iou]
  reference: table2
claims:                       # the paper's claim 3, tested by the report (docs/verdicts.md)
  - name: learned task weights beat each fixed pair
    better: softennet
    than: ["weights=0.4,0.6", "weights=0.6,0.4", "weights=0.7,0.3", "weights=1.0,1.0"]
    metrics: [rmse, a1, lumen_iou, mean_iou]
    primary: rmse             # the table's selection metric and first column (the paper's Table II has no abs_rel)
    margin: 0.1               # ~7% of rmse 1.3-1.5 here (as 0.01 is of abs_rel), 1.4x the seed sd of a paired difference (0.073)
resources: {num_cpus: 1, num_gpus: 0}
retries: 1
store: ../../runs
