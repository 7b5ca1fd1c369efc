# Table II of the paper: fixed task weights (w_d, w_l) versus learned ones (GPU scale).
name: paper-table2
description: Ablation on task weights (paper Table II)
base: base.yaml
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
    primary: rmse             # as sweeps/phantom/table2.yaml; no margin: no seed spread measured on this data yet
resources: {num_cpus: 4, num_gpus: 1}
retries: 1
store: ../../runs
